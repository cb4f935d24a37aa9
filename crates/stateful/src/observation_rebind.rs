//! Observation Rebinding (wamachine-profiles.md §2, §5): the consistency score of a predicted
//! observation against the real one, and the accept/reject rule with the κ streak.
//!
//! `e_m = sqrt(mean(((û_m − u_m)/δ_m)²))` per component m, `S = sqrt(Σ w_m e_m² / Σ w_m)`.
//! Accept iff `S < τ` and `κ < κ_max`. The prefix itself (started from the TR init under the
//! predicted condition, bounded to the profile's prefix steps, retaining latent and solver
//! history) is run by the engine; this file holds the math and the rule.

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::{During, EngineError, Result};
use crate::model::ScoreInput;
use crate::profile::OrComponent;

/// The normalized error of one component.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComponentError {
    pub name: String,
    pub weight: f64,
    /// e_m
    pub error: f64,
}

/// The consistency score S and its components.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Consistency {
    pub score: f64,
    pub components: Vec<ComponentError>,
}

/// S from the component errors: `sqrt(Σ w e² / Σ w)`.
pub fn combine(components: &[ComponentError]) -> f64 {
    let wsum: f64 = components.iter().map(|c| c.weight).sum();
    let acc: f64 = components.iter().map(|c| c.weight * c.error * c.error).sum();
    (acc / wsum).sqrt()
}

/// Computes S on the device with one host read (all `e_m²` stacked). Every profile component
/// must be among `inputs`; inputs the profile does not weight are ignored.
pub fn consistency(inputs: &[ScoreInput], profile: &[OrComponent]) -> Result<Consistency> {
    let mut squares = Vec::with_capacity(profile.len());
    for c in profile {
        let input = inputs.iter().find(|i| i.name == c.name).ok_or_else(|| {
            let have: Vec<&str> = inputs.iter().map(|i| i.name.as_str()).collect();
            EngineError::Usage(format!(
                "OR component `{}` of the profile is not among the model's score inputs ({})",
                c.name,
                have.join(", ")
            ))
        })?;
        squares.push(mean_square_error(input, c).during("OR consistency score")?);
    }
    let values: Vec<f32> =
        Tensor::stack(&squares, 0).and_then(|t| t.to_vec1::<f32>()).during("OR consistency score")?;
    let components: Vec<ComponentError> = profile
        .iter()
        .zip(values)
        .map(|(c, sq)| ComponentError { name: c.name.clone(), weight: c.weight, error: f64::from(sq).sqrt() })
        .collect();
    Ok(Consistency { score: combine(&components), components })
}

/// `mean(((û − u)/δ)²)` as a float32 scalar tensor, δ = `max(scale·delta, floor)`.
fn mean_square_error(input: &ScoreInput, c: &OrComponent) -> candle_core::Result<Tensor> {
    let p = input.predicted.to_dtype(DType::F32)?;
    let u = input.real.to_dtype(DType::F32)?;
    let diff = (p - &u)?;
    let delta = match &input.delta {
        Some(d) => d.to_dtype(DType::F32)?.affine(c.scale, 0.0)?.broadcast_as(diff.shape())?.contiguous()?,
        None => Tensor::full(c.scale as f32, diff.shape(), diff.device())?,
    };
    let delta = delta.maximum(c.floor as f32)?;
    (diff / delta)?.sqr()?.mean_all()
}

/// Why a prefix was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// S ≥ τ (or S is NaN).
    ScoreAboveTau,
    /// κ had reached κ_max (only possible if a prefix was run anyway).
    KappaLimit,
    /// A forced reject of the profile.
    Forced,
}

/// The rule's outcome.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OrVerdict {
    Accept,
    Reject(RejectReason),
}

/// τ and κ_max.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrGate {
    pub tau: f64,
    pub kappa_max: u32,
}

impl OrGate {
    /// Accept iff `S < τ` and `κ < κ_max`; a forced verdict replaces the S test, never the κ
    /// limit.
    pub fn decide(&self, score: f64, kappa: u32, forced: Option<bool>) -> OrVerdict {
        if kappa >= self.kappa_max {
            return OrVerdict::Reject(RejectReason::KappaLimit);
        }
        match forced {
            Some(true) => OrVerdict::Accept,
            Some(false) => OrVerdict::Reject(RejectReason::Forced),
            None if score < self.tau => OrVerdict::Accept,
            None => OrVerdict::Reject(RejectReason::ScoreAboveTau),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn comp(name: &str, weight: f64, scale: f64, floor: f64) -> OrComponent {
        OrComponent { name: name.into(), weight, scale, floor }
    }

    fn input(name: &str, p: &[f32], u: &[f32], delta: Option<&[f32]>) -> ScoreInput {
        let t = |v: &[f32]| Tensor::new(v, &Device::Cpu).unwrap();
        ScoreInput { name: name.into(), predicted: t(p), real: t(u), delta: delta.map(t) }
    }

    #[test]
    fn score_by_hand() {
        // image: diffs (10, −20) / 255 → mean square = (100 + 400)/2/255² → e = sqrt(250)/255.
        // state: diffs (0.1, 0.3) / 1 → e = sqrt((0.01 + 0.09)/2) = sqrt(0.05).
        let inputs =
            vec![input("image", &[110., 80.], &[100., 100.], None), input("state", &[0.1, 0.3], &[0., 0.], None)];
        let profile = vec![comp("state", 0.5, 1.0, 0.0), comp("image", 0.3, 255.0, 0.0)];
        let c = consistency(&inputs, &profile).unwrap();
        let e_img = 250f64.sqrt() / 255.0;
        let e_state = 0.05f64.sqrt();
        assert!((c.components[0].error - e_state).abs() < 1e-6);
        assert!((c.components[1].error - e_img).abs() < 1e-6);
        let want = ((0.5 * e_state * e_state + 0.3 * e_img * e_img) / 0.8).sqrt();
        assert!((c.score - want).abs() < 1e-6, "{} vs {want}", c.score);
        assert_eq!(c.components[0].name, "state", "profile order");
    }

    #[test]
    fn per_element_delta_with_floor() {
        // Motus-like state: δ = max(range, 1e-3); ranges (2, 0) → δ = (2, 1e-3).
        // diffs (1, 1e-3) → ((0.5)² + 1²)/2 = 0.625.
        let inputs = vec![input("state", &[1.0, 1e-3], &[0.0, 0.0], Some(&[2.0, 0.0]))];
        let c = consistency(&inputs, &[comp("state", 1.0, 1.0, 1e-3)]).unwrap();
        assert!((c.score - 0.625f64.sqrt()).abs() < 1e-5, "{}", c.score);
    }

    #[test]
    fn missing_component_is_named() {
        let inputs = vec![input("state", &[0.0], &[0.0], None)];
        let e = consistency(&inputs, &[comp("wrist", 1.0, 1.0, 0.0)]).unwrap_err();
        assert!(e.to_string().contains("`wrist`"), "{e}");
    }

    #[test]
    fn rule() {
        let g = OrGate { tau: 0.12, kappa_max: 3 };
        assert_eq!(g.decide(0.11, 0, None), OrVerdict::Accept);
        assert_eq!(g.decide(0.12, 0, None), OrVerdict::Reject(RejectReason::ScoreAboveTau), "strict S < τ");
        assert_eq!(g.decide(f64::NAN, 0, None), OrVerdict::Reject(RejectReason::ScoreAboveTau));
        assert_eq!(g.decide(0.0, 3, None), OrVerdict::Reject(RejectReason::KappaLimit));
        assert_eq!(g.decide(0.0, 3, Some(true)), OrVerdict::Reject(RejectReason::KappaLimit));
        assert_eq!(g.decide(5.0, 2, Some(true)), OrVerdict::Accept);
        assert_eq!(g.decide(0.0, 0, Some(false)), OrVerdict::Reject(RejectReason::Forced));
    }
}
