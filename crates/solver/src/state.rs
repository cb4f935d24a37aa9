//! The solver state as a plain value, its history, and the model-supplied post-step hook.

use std::fmt;
use std::sync::Arc;

use candle_core::{DType, Tensor};

use crate::error::{Result, SolverError};

/// What a multistep method remembers from earlier stages.
#[derive(Clone, Debug)]
pub enum History {
    /// Nothing: a fresh entry, or a single-step method (flow Euler never keeps any).
    Empty,
    /// RES 2ab: the x0 prediction of the previous stage and the σ it was made at.
    PrevX0 { x0: Tensor, sigma: f64 },
}

/// Where a trajectory stands: the latent entering model call `stage` plus the solver history.
/// A plain value: cloning it is a snapshot (tensors are shared, never mutated in place), and
/// stepping a clone equals stepping the original.
///
/// `stage == num_stages` means finished; the latent is then the sample.
#[derive(Clone, Debug)]
pub struct SolverState {
    stage: usize,
    latent: Tensor,
    history: History,
}

impl SolverState {
    /// A state from its parts, e.g. one retained elsewhere; hand it to `Solver::resume`, which
    /// validates it against the schedule.
    pub fn new(stage: usize, latent: Tensor, history: History) -> Self {
        Self { stage, latent, history }
    }

    /// Index of the model call this latent enters.
    pub fn stage(&self) -> usize {
        self.stage
    }

    /// The latent in the solver's state dtype (float64 for RES).
    pub fn latent(&self) -> &Tensor {
        &self.latent
    }

    pub fn history(&self) -> &History {
        &self.history
    }
}

/// A model-supplied projection the solver applies to every latent it produces as entering a
/// stage: after each update (the latent entering `stage` = k + 1, the finished state included)
/// and to the entry latent of `start` / `resume`. Fast-WAM and Motus overwrite video latent
/// frame 0 with the clean observation latent here.
///
/// It must be a projection (applying it twice equals applying it once) and must keep shape and
/// dtype; then resuming a clone under the same hook is bit-identical to never having paused,
/// and resuming under a rebound hook (a new observation) takes effect at the first resumed call.
/// The latent arrives in the solver's state dtype.
pub trait PostStep: Send + Sync {
    fn apply(&self, latent: Tensor, stage: usize) -> candle_core::Result<Tensor>;
}

impl<F> PostStep for F
where
    F: Fn(Tensor, usize) -> candle_core::Result<Tensor> + Send + Sync,
{
    fn apply(&self, latent: Tensor, stage: usize) -> candle_core::Result<Tensor> {
        self(latent, stage)
    }
}

/// The per-solver options shared by both methods: the post-step hook and the finite check.
#[derive(Clone)]
pub(crate) struct StepOptions {
    post_step: Option<Arc<dyn PostStep>>,
    check_finite: bool,
}

impl Default for StepOptions {
    fn default() -> Self {
        Self { post_step: None, check_finite: true }
    }
}

impl fmt::Debug for StepOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("StepOptions")
            .field("post_step", &self.post_step.as_ref().map(|_| "<hook>"))
            .field("check_finite", &self.check_finite)
            .finish()
    }
}

impl StepOptions {
    pub(crate) fn set_post_step(&mut self, hook: Arc<dyn PostStep>) {
        self.post_step = Some(hook);
    }

    pub(crate) fn set_check_finite(&mut self, on: bool) {
        self.check_finite = on;
    }

    /// Applies the hook to the latent entering `stage`; it must keep shape and dtype.
    pub(crate) fn project(&self, latent: Tensor, stage: usize) -> Result<Tensor> {
        let Some(hook) = &self.post_step else {
            return Ok(latent);
        };
        let (dims, dtype) = (latent.dims().to_vec(), latent.dtype());
        let out = hook.apply(latent, stage)?;
        if out.dims() != dims.as_slice() {
            return Err(SolverError::ShapeMismatch {
                what: "post-step hook output",
                got: out.dims().to_vec(),
                latent: dims,
            });
        }
        if out.dtype() != dtype {
            return Err(SolverError::DTypeMismatch {
                what: "post-step hook output",
                got: out.dtype(),
                expected: dtype,
            });
        }
        Ok(out)
    }

    /// Rejects a model output of the wrong shape or dtype, and (with the check on) one holding
    /// NaN or ±inf. The check costs one reduction and one scalar read on the host.
    pub(crate) fn check_output(&self, output: &Tensor, latent: &Tensor, stage: usize) -> Result<()> {
        ensure_float("model output", output)?;
        ensure_same_shape("model output", output, latent)?;
        if self.check_finite {
            let count = non_finite_count(output)?;
            if count > 0 {
                return Err(SolverError::NonFinite { stage, count });
            }
        }
        Ok(())
    }
}

/// Number of NaN/±inf entries: `0·x` is 0 exactly where x is finite and NaN elsewhere, so one
/// sum tells whether any is non-finite; only then are they counted.
fn non_finite_count(x: &Tensor) -> Result<usize> {
    let zero_or_nan = x.affine(0.0, 0.0)?;
    let sum = zero_or_nan.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    if sum == 0.0 {
        return Ok(0);
    }
    let count = zero_or_nan.ne(&zero_or_nan.zeros_like()?)?.to_dtype(DType::U32)?.sum_all()?.to_scalar::<u32>()?;
    Ok(count as usize)
}

pub(crate) fn ensure_float(what: &'static str, t: &Tensor) -> Result<()> {
    match t.dtype() {
        DType::F16 | DType::BF16 | DType::F32 | DType::F64 => Ok(()),
        dtype => Err(SolverError::UnsupportedDType { what, dtype }),
    }
}

pub(crate) fn ensure_same_shape(what: &'static str, t: &Tensor, latent: &Tensor) -> Result<()> {
    if t.dims() == latent.dims() {
        Ok(())
    } else {
        Err(SolverError::ShapeMismatch { what, got: t.dims().to_vec(), latent: latent.dims().to_vec() })
    }
}

/// The stage checks of `start` (entry stage < n) and `resume` (stage ≤ n).
pub(crate) fn ensure_stage(stage: usize, limit: usize) -> Result<()> {
    if stage < limit {
        Ok(())
    } else {
        Err(SolverError::StageOutOfRange { stage, limit })
    }
}

/// `step` and `model_input` need a state that has not passed the last stage.
pub(crate) fn ensure_not_done(state: &SolverState, num_stages: usize) -> Result<()> {
    if state.stage() < num_stages {
        Ok(())
    } else {
        Err(SolverError::Finished { stage: state.stage(), num_stages })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn counts_non_finite_values() {
        let x = Tensor::new(&[1.0f32, f32::NAN, 3.0, f32::INFINITY, f32::NEG_INFINITY], &Device::Cpu).unwrap();
        assert_eq!(non_finite_count(&x).unwrap(), 3);
        let y = Tensor::new(&[1.0f64, -2.0, f64::MAX], &Device::Cpu).unwrap();
        assert_eq!(non_finite_count(&y).unwrap(), 0);
    }

    #[test]
    fn hook_must_keep_shape_and_dtype() {
        let x = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
        let mut opts = StepOptions::default();
        opts.set_post_step(Arc::new(|x: Tensor, _: usize| x.narrow(1, 0, 2)));
        assert!(matches!(opts.project(x.clone(), 1), Err(SolverError::ShapeMismatch { .. })));
        opts.set_post_step(Arc::new(|x: Tensor, _: usize| x.to_dtype(DType::F64)));
        assert!(matches!(opts.project(x, 1), Err(SolverError::DTypeMismatch { .. })));
    }
}
