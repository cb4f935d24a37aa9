//! Residual Rescaling (wamachine-profiles.md §3): reuse of the middle layers' residual across
//! denoising steps.
//!
//! Boundaries `0 < q < s < e < L`. After a full step a: `p_a = h_s − h_q`, `R_a = h_e − h_s`.
//! At step i the head and probe run, `p_i = h_s(i) − h_q(i)`, and per stream
//! `α = clamp(mean(p_i⊙p_a) / max(mean(p_a⊙p_a), ε), α_min, α_max)`; the middle is reused iff
//! `cos(p_i, p_a) ≥ γ_cos` and `‖p_i − α p_a‖₂ / ‖p_i‖₂ ≤ γ_fit` for **every** stream (joint
//! execution: one α per stream, skip only if all pass). Reuse: `h_e = h_s + α·R_a` with the
//! retained state unchanged; otherwise the middle runs and (p_a, R_a) is refreshed.
//!
//! Everything the gate needs is in [`Hidden::gram`] (`[Σ p_i⊙p_a, Σ p_i², Σ p_a²]` per stream),
//! read to the host in one transfer together with the finiteness flag of `R_a`;
//! [`RrGate::decide`] turns that read into the step's [`RrDecision`].
//!
//! **Layer state and paths.** The layer state (p_a, R_a) belongs to one path of one branch (see
//! [`crate::PathKind`]): it is empty when the path starts, so the path's first step is a full
//! step that establishes it; every later step of the path attempts reuse. An accepted prefix and
//! its continuation are one path: the state carries across the rebinding and the gate re-checks
//! it under the real condition (profile `rr.reset_on_rebind = true` drops it instead). A path on
//! which the branch's profile does not list RR runs every step in full and keeps no state.

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};
use wamachine_core::{Hidden, Stream};

use crate::machine::{RrDecision, Verdict};
use crate::profile::RrProfile;
use crate::safety::NonFiniteSource;

/// The gate's thresholds and bounds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RrGate {
    pub gamma_cos: f64,
    pub gamma_fit: f64,
    pub alpha_min: f64,
    pub alpha_max: f64,
    pub eps: f64,
}

impl From<&RrProfile> for RrGate {
    fn from(p: &RrProfile) -> Self {
        Self {
            gamma_cos: p.gamma_cos,
            gamma_fit: p.gamma_fit,
            alpha_min: p.alpha_min,
            alpha_max: p.alpha_max,
            eps: p.eps,
        }
    }
}

/// The gate evidence of one stream.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StreamGate {
    pub stream: Stream,
    pub cos: f64,
    /// Relative fit error `‖p_i − α p_a‖₂ / ‖p_i‖₂`.
    pub fit: f64,
    pub alpha: f64,
    /// `cos ≥ γ_cos && fit ≤ γ_fit`.
    pub passed: bool,
}

/// The sufficient statistics of one stream: `ab = Σ p_i⊙p_a`, `aa = Σ p_i²`, `bb = Σ p_a²` over
/// `n` elements.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gram {
    pub ab: f64,
    pub aa: f64,
    pub bb: f64,
    pub n: usize,
}

impl RrGate {
    /// α, cos, fit and the verdict of one stream.
    pub fn evaluate(&self, stream: Stream, g: Gram) -> StreamGate {
        let n = g.n.max(1) as f64;
        let (mean_ab, mean_bb) = (g.ab / n, g.bb / n);
        let alpha = (mean_ab / mean_bb.max(self.eps)).clamp(self.alpha_min, self.alpha_max);
        let norms = (g.aa * g.bb).sqrt();
        let cos = if norms > 0.0 { g.ab / norms } else { 0.0 };
        // ‖p_i − α p_a‖² = Σp_i² − 2α Σp_i p_a + α² Σp_a² (clamped at 0 against rounding).
        let residual = (g.aa - 2.0 * alpha * g.ab + alpha * alpha * g.bb).max(0.0).sqrt();
        let fit = if g.aa > 0.0 {
            residual / g.aa.sqrt()
        } else if residual == 0.0 {
            0.0
        } else {
            f64::INFINITY
        };
        // NaN evidence never passes.
        let passed = cos >= self.gamma_cos && fit <= self.gamma_fit;
        StreamGate { stream, cos, fit, alpha, passed }
    }

    /// The decision of a step whose path holds layer state: the statistics of `p_i` against
    /// the retained `(p_a, R_a)` in one host read ([`gate_read`]), then reuse iff every stream
    /// passes — or as `forced` says (the statistics are computed either way). `Err` names the
    /// non-finite value the read found.
    pub fn decide(
        &self,
        probe: &Hidden,
        retained: &LayerState,
        forced: Option<bool>,
    ) -> candle_core::Result<Result<RrDecision, NonFiniteSource>> {
        let read = gate_read(probe, retained)?;
        if let Some(source) = read.non_finite() {
            return Ok(Err(source));
        }
        let streams: Vec<StreamGate> = probe.names().zip(&read.grams).map(|(s, g)| self.evaluate(s, *g)).collect();
        let verdict = if forced.is_some() { Verdict::Forced } else { Verdict::Natural };
        let reuse = forced.unwrap_or_else(|| streams.iter().all(|g| g.passed));
        Ok(Ok(if reuse { RrDecision::Reuse { streams, verdict } } else { RrDecision::Recompute { streams, verdict } }))
    }
}

/// The retained layer state of a branch path: `p_a` and `R_a` of the last full step.
#[derive(Clone, Debug)]
pub struct LayerState {
    pub probe: Hidden,
    pub middle: Hidden,
}

/// What one gate read returned: the per-stream statistics plus finiteness flags.
#[derive(Clone, Debug)]
pub struct GateRead {
    pub grams: Vec<Gram>,
    /// `R_a` holds only finite values.
    pub middle_finite: bool,
}

impl GateRead {
    /// Σ p_a² is non-finite for some stream (the retained probe residual is corrupt).
    pub fn retained_probe_finite(&self) -> bool {
        self.grams.iter().all(|g| g.bb.is_finite())
    }

    /// Σ p_i² is non-finite for some stream (this step's hidden state is corrupt).
    pub fn current_probe_finite(&self) -> bool {
        self.grams.iter().all(|g| g.aa.is_finite() && g.ab.is_finite())
    }

    /// The first non-finite value the read found: the retained p_a, the retained R_a, or this
    /// step's p_i.
    pub fn non_finite(&self) -> Option<NonFiniteSource> {
        if !self.retained_probe_finite() {
            Some(NonFiniteSource::ProbeResidual)
        } else if !self.middle_finite {
            Some(NonFiniteSource::MiddleResidual)
        } else if !self.current_probe_finite() {
            Some(NonFiniteSource::Hidden)
        } else {
            None
        }
    }
}

/// `Σ (x − x)` as an f32 scalar tensor: 0 iff every entry is finite (NaN otherwise).
#[allow(clippy::eq_op)] // x − x is the finiteness test: 0 for finite entries, NaN for NaN/±inf
pub(crate) fn finite_flag(x: &Tensor) -> candle_core::Result<Tensor> {
    (x - x)?.sum_all()?.to_dtype(DType::F32)
}

/// The flag of every stream of a hidden state, summed.
pub(crate) fn hidden_flag(h: &Hidden) -> candle_core::Result<Tensor> {
    let flags = h.iter().map(|(_, t)| finite_flag(t)).collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::stack(&flags, 0)?.sum_all()
}

/// Computes the gate statistics of `p_i` against the retained state and reads them to the host
/// in one transfer: `[ab, aa, bb] × streams, flag(R_a)`.
pub fn gate_read(probe: &Hidden, retained: &LayerState) -> candle_core::Result<GateRead> {
    let gram = probe.gram(&retained.probe)?.flatten_all()?;
    let flag = hidden_flag(&retained.middle)?.reshape(1)?;
    let values = Tensor::cat(&[gram, flag], 0)?.to_vec1::<f32>()?;
    let counts = probe.elem_counts();
    let grams = counts
        .iter()
        .enumerate()
        .map(|(k, &n)| Gram { ab: values[3 * k] as f64, aa: values[3 * k + 1] as f64, bb: values[3 * k + 2] as f64, n })
        .collect();
    Ok(GateRead { grams, middle_finite: values[3 * counts.len()] == 0.0 })
}

/// `h_e = h_s + α_k·R_a` per stream.
pub fn reuse(h_s: &Hidden, retained: &LayerState, gates: &[StreamGate]) -> candle_core::Result<Hidden> {
    let alphas: Vec<f64> = gates.iter().map(|g| g.alpha).collect();
    h_s.add_scaled(&retained.middle, &alphas)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn gate() -> RrGate {
        RrGate { gamma_cos: 0.95, gamma_fit: 0.4, alpha_min: 1.0, alpha_max: 1.25, eps: 1e-8 }
    }

    fn h(streams: &[(Stream, &[f32])]) -> Hidden {
        Hidden::new(streams.iter().map(|(s, v)| (*s, Tensor::new(*v, &Device::Cpu).unwrap())).collect()).unwrap()
    }

    #[test]
    fn alpha_cos_fit_by_hand() {
        // p_i = (2.2, 0), p_a = (2, 0): mean ratio 1.1 → α = 1.1, cos 1, fit 0.
        let g = gate().evaluate(Stream::Joint, Gram { ab: 4.4, aa: 4.84, bb: 4.0, n: 2 });
        assert!((g.alpha - 1.1).abs() < 1e-12 && (g.cos - 1.0).abs() < 1e-12 && g.fit.abs() < 1e-7 && g.passed);
        // p_i = (1, 1), p_a = (1, 0): ab 1, aa 2, bb 1 → ratio 1 → α = 1; cos = 1/√2 ≈ 0.7071;
        // ‖(0, 1)‖/‖(1, 1)‖ = 1/√2.
        let g = gate().evaluate(Stream::Video, Gram { ab: 1.0, aa: 2.0, bb: 1.0, n: 2 });
        assert_eq!(g.alpha, 1.0);
        assert!((g.cos - 0.5f64.sqrt()).abs() < 1e-12 && (g.fit - 0.5f64.sqrt()).abs() < 1e-12 && !g.passed);
        // Ratio 3 clamps to α_max = 1.25: p_i = (3), p_a = (1): fit = |3 − 1.25|/3.
        let g = gate().evaluate(Stream::Action, Gram { ab: 3.0, aa: 9.0, bb: 1.0, n: 1 });
        assert_eq!(g.alpha, 1.25);
        assert!((g.fit - 1.75 / 3.0).abs() < 1e-12 && !g.passed, "cos passes, fit fails");
        // Ratio 0.5 clamps to α_min = 1: p_i = (1), p_a = (2): fit = |1 − 2|/1 = 1.
        let g = gate().evaluate(Stream::Und, Gram { ab: 2.0, aa: 1.0, bb: 4.0, n: 1 });
        assert_eq!((g.alpha, g.fit), (1.0, 1.0));
        // ε guards a vanishing p_a: mean(p_a²) = 1e-12 < ε → denominator ε.
        let g = gate().evaluate(Stream::Joint, Gram { ab: 1e-9, aa: 1.0, bb: 1e-12, n: 1 });
        assert_eq!(g.alpha, 1.0);
        assert!((g.cos - 1e-9 / 1e-6).abs() < 1e-12);
        // NaN evidence fails.
        assert!(!gate().evaluate(Stream::Joint, Gram { ab: f64::NAN, aa: 1.0, bb: 1.0, n: 1 }).passed);
        // Thresholds are inclusive: cos = γ_cos passes.
        let g = RrGate { gamma_cos: 1.0, gamma_fit: 0.0, ..gate() }
            .evaluate(Stream::Joint, Gram { ab: 4.0, aa: 4.0, bb: 4.0, n: 1 });
        assert!(g.passed);
    }

    #[test]
    fn gate_read_and_reuse_on_tensors() {
        let p_a = h(&[(Stream::Video, &[1.0, 0.0]), (Stream::Action, &[2.0])]);
        let r_a = h(&[(Stream::Video, &[0.5, 0.5]), (Stream::Action, &[-1.0])]);
        let p_i = h(&[(Stream::Video, &[1.1, 0.0]), (Stream::Action, &[2.0])]);
        let state = LayerState { probe: p_a, middle: r_a };
        let read = gate_read(&p_i, &state).unwrap();
        assert!(read.middle_finite && read.retained_probe_finite() && read.current_probe_finite());
        assert_eq!(read.grams[0], Gram { ab: 1.1f32 as f64, aa: (1.1f32 * 1.1f32) as f64, bb: 1.0, n: 2 });
        let gates: Vec<_> =
            read.grams.iter().zip([Stream::Video, Stream::Action]).map(|(g, s)| gate().evaluate(s, *g)).collect();
        assert!((gates[0].alpha - 1.1).abs() < 1e-6 && gates[1].alpha == 1.0);
        let h_s = h(&[(Stream::Video, &[0.0, 1.0]), (Stream::Action, &[3.0])]);
        let h_e = reuse(&h_s, &state, &gates).unwrap();
        let v = h_e.get(Stream::Video).unwrap().to_vec1::<f32>().unwrap();
        assert!((v[0] - 0.55).abs() < 1e-6 && (v[1] - 1.55).abs() < 1e-6, "{v:?}");
        assert_eq!(h_e.get(Stream::Action).unwrap().to_vec1::<f32>().unwrap(), vec![2.0]);
        // retained state unchanged
        assert_eq!(state.middle.get(Stream::Action).unwrap().to_vec1::<f32>().unwrap(), vec![-1.0]);

        let bad = LayerState {
            probe: state.probe.clone(),
            middle: h(&[(Stream::Video, &[f32::NAN, 0.0]), (Stream::Action, &[0.0])]),
        };
        assert!(!gate_read(&p_i, &bad).unwrap().middle_finite);
        let bad = LayerState {
            probe: h(&[(Stream::Video, &[f32::INFINITY, 0.0]), (Stream::Action, &[0.0])]),
            middle: state.middle,
        };
        assert!(!gate_read(&p_i, &bad).unwrap().retained_probe_finite());
    }

    #[test]
    fn decide_reuses_recomputes_or_names_the_non_finite_value() {
        let p_a = h(&[(Stream::Video, &[1.0, 0.0]), (Stream::Action, &[2.0])]);
        let r_a = h(&[(Stream::Video, &[0.5, 0.5]), (Stream::Action, &[-1.0])]);
        let state = LayerState { probe: p_a, middle: r_a };
        let close = h(&[(Stream::Video, &[1.1, 0.0]), (Stream::Action, &[2.0])]);
        let far = h(&[(Stream::Video, &[0.0, 1.0]), (Stream::Action, &[2.0])]);
        let decide = |p: &Hidden, forced| gate().decide(p, &state, forced).unwrap().unwrap();
        let d = decide(&close, None);
        assert!(matches!(d, RrDecision::Reuse { verdict: Verdict::Natural, .. }), "{d:?}");
        assert!((d.alpha(Stream::Video).unwrap() - 1.1).abs() < 1e-6);
        assert!(matches!(decide(&far, None), RrDecision::Recompute { verdict: Verdict::Natural, .. }));
        // A forced verdict overrides the test; the evidence is still that of the test.
        let d = decide(&far, Some(true));
        assert!(matches!(&d, RrDecision::Reuse { verdict: Verdict::Forced, streams } if !streams[0].passed));
        assert!(matches!(decide(&close, Some(false)), RrDecision::Recompute { verdict: Verdict::Forced, .. }));
        let nan = h(&[(Stream::Video, &[f32::NAN, 0.0]), (Stream::Action, &[2.0])]);
        assert_eq!(gate().decide(&nan, &state, Some(true)).unwrap(), Err(NonFiniteSource::Hidden));
        let bad = LayerState { probe: state.probe.clone(), middle: nan };
        assert_eq!(gate().decide(&close, &bad, None).unwrap(), Err(NonFiniteSource::MiddleResidual));
    }
}
