//! RTC — real-time chunking (Black, Galliker & Levine 2025, "Real-Time Execution of Action
//! Chunking Flow Policies"; official code `real-time-chunking-kinetix`), as a mode of the engine.
//!
//! Planning runs while the previous chunk executes: the `d` actions executed during the
//! inference delay come from the previous chunk A_prev (aligned to the new observation, i.e.
//! advanced by the `s` actions executed since it was planned), the new chunk supplies the
//! actions `d..s`, and the next plan starts after `s` actions:
//! `executed = A_prev[s .. s + d] ++ A_new[d .. s]` (the first replan of an episode executes
//! `A_new[0 .. s]`).
//!
//! The new chunk is inpainted against the reference `Y = A_prev[s ..]` (zero-padded) with
//! prefix weights `W` ([`prefix_weights`]: 1 on the frozen `0..d`, decaying over `d..H − s`, 0
//! after) by ΠGDM guidance through the network at every denoising step:
//! `g = (∂a(x̂0)/∂x)ᵀ · W ⊙ (Y − a(x̂0))` (a vector–Jacobian product, `a` the model's action
//! readout of the clean estimate), and the clean estimate moves to `x̂0 + σ·w·g` with
//! [`guidance_weight`] `w = min(β, (1 − τ)/τ · (τ² + (1 − τ)²)/(1 − τ)²)` at the step's τ — in
//! the official flow convention the velocity correction `v + w·g`.

use candle_core::{Result, Tensor, Var};
use serde::{Deserialize, Serialize};

/// The shape of the prefix weights over the soft region `d..H − s` (official
/// `PrefixAttentionSchedule`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefixSchedule {
    /// `w·(e^w − 1)/(e − 1)` of the linear ramp (the paper's soft masking).
    Exp,
    /// The linear ramp from 1 to 0.
    Linear,
    /// 1 on every position before `H − s`.
    Ones,
    /// Hard masking: 1 on the frozen `0..d` only.
    Zeros,
}

/// `[profile.baselines.rtc]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtcProfile {
    /// d: actions executed while a replan runs (from the previous chunk).
    pub delay: usize,
    /// s: actions executed per replan (s ≥ d, s + d ≤ H).
    pub execute: usize,
    /// β: the guidance weight's clip.
    pub max_guidance: f64,
    pub schedule: PrefixSchedule,
}

/// The official `get_prefix_weights(start = d, end = H − s, total = H)`: 1 before `start`, a
/// ramp `clip((start − 1 − j)/(end − start + 1) + 1, 0, 1)` shaped by `schedule`, 0 from `end`
/// on; `start` is lowered to `end` when it exceeds it.
pub fn prefix_weights(start: usize, end: usize, total: usize, schedule: PrefixSchedule) -> Vec<f64> {
    let start = start.min(end);
    (0..total)
        .map(|j| {
            if j >= end {
                return 0.0;
            }
            let ramp = ((start as f64 - 1.0 - j as f64) / (end as f64 - start as f64 + 1.0) + 1.0).clamp(0.0, 1.0);
            match schedule {
                PrefixSchedule::Ones => 1.0,
                PrefixSchedule::Zeros => f64::from(j < start),
                PrefixSchedule::Linear => ramp,
                PrefixSchedule::Exp => ramp * ramp.exp_m1() / (std::f64::consts::E - 1.0),
            }
        })
        .collect()
}

/// The ΠGDM guidance weight at τ (the official constants): `min(β, c/r²)` with
/// `c = (1 − τ)/τ` (∞ at τ = 0) and `1/r² = (τ² + (1 − τ)²)/(1 − τ)²`.
pub fn guidance_weight(tau: f64, max: f64) -> f64 {
    let c = if tau <= 0.0 { f64::INFINITY } else { (1.0 - tau) / tau };
    let inv_r2 = (tau * tau + (1.0 - tau) * (1.0 - tau)) / ((1.0 - tau) * (1.0 - tau));
    let w = c * inv_r2;
    if w.is_nan() {
        max
    } else {
        w.min(max)
    }
}

/// The guidance direction `g = (∂a/∂x)ᵀ · W ⊙ (Y − a)` at the tracked input `x`, `a` `[H, D]`
/// the action rows computed from it, `W` `[H, 1]`: one backward pass (the vector–Jacobian
/// product) of `Σ a ⊙ stop_gradient(W ⊙ (Y − a))`. Zero where `a` does not depend on `x`.
pub fn guidance_direction(x: &Var, a: &Tensor, target: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let error = target.broadcast_sub(&a.detach())?.broadcast_mul(weights)?;
    let grads = (a * error)?.sum_all()?.backward()?;
    match grads.get(x.as_tensor()) {
        Some(g) => Ok(g.clone()),
        None => x.as_tensor().zeros_like(),
    }
}

/// The reference `Y` `[H, D]` of the next chunk: `prev[s ..]` followed by `s` zero rows.
pub fn reference(prev: &Tensor, executed: usize) -> Result<Tensor> {
    let (h, d) = prev.dims2()?;
    let s = executed.min(h);
    let zeros = Tensor::zeros((s, d), prev.dtype(), prev.device())?;
    Tensor::cat(&[&prev.narrow(0, s, h - s)?, &zeros], 0)
}

/// The rows executed this cycle: `prev[s .. s + d] ++ new[d .. s]`, or `new[0 .. s]` without
/// a previous chunk. Rows are `action_dim` wide.
pub fn executed_rows(prev: Option<&[f32]>, new: &[f32], action_dim: usize, delay: usize, execute: usize) -> Vec<f32> {
    let row = |v: &[f32], j: usize| v[j * action_dim..(j + 1) * action_dim].to_vec();
    match prev {
        None => (0..execute).flat_map(|j| row(new, j)).collect(),
        Some(prev) => {
            (0..delay).map(|j| row(prev, execute + j)).chain((delay..execute).map(|j| row(new, j))).flatten().collect()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn prefix_weights_match_the_official_docstring() {
        // get_prefix_weights(2, 6, 10, "linear"): 1 1 4/5 3/5 2/5 1/5 0 0 0 0
        let w = prefix_weights(2, 6, 10, PrefixSchedule::Linear);
        let want = [1.0, 1.0, 0.8, 0.6, 0.4, 0.2, 0.0, 0.0, 0.0, 0.0];
        assert!(w.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{w:?}");
        // exp shapes the ramp, keeps the frozen prefix at 1 and the tail at 0
        let e = prefix_weights(2, 6, 10, PrefixSchedule::Exp);
        assert_eq!((e[0], e[1], e[6]), (1.0, 1.0, 0.0));
        assert!((e[2] - 0.8 * 0.8f64.exp_m1() / 1f64.exp_m1()).abs() < 1e-12);
        assert_eq!(prefix_weights(2, 6, 10, PrefixSchedule::Zeros), [1., 1., 0., 0., 0., 0., 0., 0., 0., 0.]);
        // start beyond end is pulled back to end
        assert_eq!(prefix_weights(5, 3, 6, PrefixSchedule::Zeros), [1., 1., 1., 0., 0., 0.]);
    }

    #[test]
    fn guidance_weight_clips_at_the_noise_end() {
        assert_eq!(guidance_weight(0.0, 5.0), 5.0);
        // τ = 0.5: c = 1, 1/r² = 0.5/0.25 = 2
        assert!((guidance_weight(0.5, 5.0) - 2.0).abs() < 1e-12);
        assert_eq!(guidance_weight(0.9, 5.0), 5.0);
    }

    #[test]
    fn executed_and_reference_align_with_the_new_observation() {
        // H = 4, D = 1: prev [10, 11, 12, 13], new [20, 21, 22, 23], d = 1, s = 2
        let prev = [10f32, 11., 12., 13.];
        let new = [20f32, 21., 22., 23.];
        assert_eq!(executed_rows(Some(&prev), &new, 1, 1, 2), vec![12., 21.]);
        assert_eq!(executed_rows(None, &new, 1, 1, 2), vec![20., 21.]);
        let y = reference(&Tensor::new(&[[20f32], [21.], [22.], [23.]], &Device::Cpu).unwrap(), 2).unwrap();
        assert_eq!(y.to_vec2::<f32>().unwrap(), vec![vec![22.], vec![23.], vec![0.], vec![0.]]);
    }
}
