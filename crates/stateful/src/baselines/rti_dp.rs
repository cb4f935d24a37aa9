//! RTI-DP — the real-time iteration scheme for diffusion policies (Duan, Yin & Kragic 2025,
//! "Real-time Iteration Scheme for Diffusion Policy"), as a mode of the engine:
//!
//! - every replan executes `execute` actions of its chunk (the paper: one, receding horizon);
//! - the first replan of an episode is native;
//! - a later replan initialises each branch from the previous replan's final sample x̄ — the
//!   warm start `w` of every track ([`WarmStart`]: the action chunk advanced by `execute`
//!   positions, the first ones dropped and the last one repeated, as the official code's
//!   `cat([guess[:, 1:], guess[:, -1:]])`) — enters at `entry_stage`, re-noised to its σ when
//!   `renoise` (`x = w + σ·ε` in σ space, `(1 − σ)·w + σ·ε` for flow latents), and runs `steps`
//!   model calls; a trajectory that stops before the end takes its last call's clean estimate
//!   x̂0 as the sample (one call at noise level σ_e, then straight to σ = 0);
//! - the sample is relaxed towards the warm start: `x = w + λ·(x̂ − w)` (λ = 1: the plain
//!   iteration).

use std::collections::BTreeMap;

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// How a track's warm start is built from the previous replan's final sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WarmStart {
    /// The model's action chunk advanced by the executed actions (the rest of the latent kept).
    Actions,
    /// The time axis advanced by the executed fraction of the chunk, linearly interpolated
    /// between slots, the last slot held (Motus's predicted video).
    Interpolate,
    /// The sample as it is.
    Keep,
    /// No warm start: the native fresh noise at the entry stage.
    Fresh,
}

/// One branch's later replans.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtiDpBranch {
    pub name: String,
    /// The stage a later replan enters.
    pub entry_stage: usize,
    /// Model calls of a later replan (≥ 1; fewer than the stages left: the last call's x̂0 is
    /// the sample).
    pub steps: usize,
    /// Add the entry stage's noise to the warm start.
    pub renoise: bool,
    /// λ of `x = w + λ·(x̂ − w)`.
    pub relaxation: f64,
    /// The warm start of every track, by track name.
    pub warm: BTreeMap<String, WarmStart>,
}

/// `[profile.baselines.rti_dp]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtiDpProfile {
    /// Actions executed per replan.
    pub execute: usize,
    pub branch: Vec<RtiDpBranch>,
}

/// `[H, D]` rows advanced by `by`: row `j` becomes row `min(j + by, H − 1)`.
pub fn advance_rows(rows: &Tensor, by: usize) -> Result<Tensor> {
    let h = rows.dim(0)?;
    let index: Vec<u32> = (0..h).map(|j| (j + by).min(h - 1) as u32).collect();
    rows.index_select(&Tensor::new(index.as_slice(), rows.device())?, 0)
}

/// `x` advanced along `axis` by `shift` slots (a real number ≥ 0): slot `j` becomes
/// `(1 − f)·x[k] + f·x[k + 1]` with `k = j + ⌊shift⌋`, `f = shift − ⌊shift⌋`, indices held at
/// the last slot.
pub fn advance_slots(x: &Tensor, axis: usize, shift: f64) -> Result<Tensor> {
    let n = x.dim(axis)?;
    let (whole, frac) = (shift.floor() as usize, shift - shift.floor());
    let pick = |offset: usize| -> Result<Tensor> {
        let index: Vec<u32> = (0..n).map(|j| (j + whole + offset).min(n - 1) as u32).collect();
        x.index_select(&Tensor::new(index.as_slice(), x.device())?, axis)
    };
    let lo = pick(0)?;
    if frac == 0.0 {
        return Ok(lo);
    }
    lo.affine(1.0 - frac, 0.0)? + pick(1)?.affine(frac, 0.0)?
}

/// `w + λ·(x̂ − w)`.
pub fn relax(warm: &Tensor, estimate: &Tensor, lambda: f64) -> Result<Tensor> {
    let warm = warm.to_dtype(estimate.dtype())?;
    &warm + (estimate - &warm)?.affine(lambda, 0.0)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn rows() -> Tensor {
        Tensor::new(&[[0f32, 1.], [2., 3.], [4., 5.], [6., 7.]], &Device::Cpu).unwrap()
    }

    #[test]
    fn rows_drop_the_executed_and_repeat_the_last() {
        let a = advance_rows(&rows(), 1).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(a, vec![vec![2., 3.], vec![4., 5.], vec![6., 7.], vec![6., 7.]]);
        let a = advance_rows(&rows(), 3).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(a, vec![vec![6., 7.]; 4]);
    }

    #[test]
    fn slots_interpolate_and_hold_the_last() {
        let x = Tensor::new(&[0f32, 10., 20.], &Device::Cpu).unwrap();
        assert_eq!(advance_slots(&x, 0, 0.25).unwrap().to_vec1::<f32>().unwrap(), vec![2.5, 12.5, 20.]);
        assert_eq!(advance_slots(&x, 0, 1.0).unwrap().to_vec1::<f32>().unwrap(), vec![10., 20., 20.]);
    }

    #[test]
    fn relaxation_blends_towards_the_estimate() {
        let w = Tensor::new(&[1f32, 1.], &Device::Cpu).unwrap();
        let x = Tensor::new(&[3f32, -1.], &Device::Cpu).unwrap();
        assert_eq!(relax(&w, &x, 0.5).unwrap().to_vec1::<f32>().unwrap(), vec![2., 0.]);
        assert_eq!(relax(&w, &x, 1.0).unwrap().to_vec1::<f32>().unwrap(), vec![3., -1.]);
    }
}
