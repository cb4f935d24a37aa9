//! Flow-matching Euler on velocity (Fast-WAM §5, Motus §7):
//! `x_{k+1} = x_k + Δ_k·v̂(x_k, t_k)`, `Δ_k = σ_{k+1} − σ_k`, model time input `t_k = 1000·σ_k`.

use std::sync::Arc;

use candle_core::Tensor;

use crate::error::{Result, SolverError};
use crate::schedule::{FlowConfig, Schedule};
use crate::state::{ensure_float, ensure_not_done, ensure_stage, History, PostStep, SolverState, StepOptions};
use crate::{Prediction, Solver};

/// The Fast-WAM / Motus sampler, one instance per branch (video, action). The state keeps the
/// dtype of the latent given to `start` (float32 for the goldens, bf16 for a bf16 deployment);
/// the model output (a velocity) is cast to it and `x + v·Δ_k` is evaluated in it, as
/// `x_in + pred * delta` in the official code. No history.
#[derive(Clone, Debug)]
pub struct FlowEuler {
    config: FlowConfig,
    schedule: Schedule,
    deltas: Vec<f64>,
    options: StepOptions,
}

impl FlowEuler {
    pub fn new(config: FlowConfig) -> Result<Self> {
        let (schedule, deltas) = config.build()?;
        Ok(Self { config, schedule, deltas, options: StepOptions::default() })
    }

    /// Δ_k of every stage, rounded as the schedule's precision says (float32 `σ_{k+1} − σ_k`;
    /// bf16 of that for `Bf16Inputs`; bf16 `t_{k+1} − t_k` for `Bf16Linspace`).
    pub fn step_sizes(&self) -> &[f64] {
        &self.deltas
    }

    /// The config this solver was built from.
    pub fn config(&self) -> &FlowConfig {
        &self.config
    }

    /// Sets the post-step hook (see [`PostStep`]): the frame-0 reset of the video branch.
    pub fn with_post_step(mut self, hook: impl PostStep + 'static) -> Self {
        self.options.set_post_step(Arc::new(hook));
        self
    }

    /// Turns the non-finite check of model outputs on (default) or off.
    pub fn with_finite_check(mut self, on: bool) -> Self {
        self.options.set_check_finite(on);
        self
    }
}

impl Solver for FlowEuler {
    fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    fn prediction(&self) -> Prediction {
        Prediction::FlowVelocity
    }

    fn start(&self, latent: &Tensor, stage: usize) -> Result<SolverState> {
        ensure_stage(stage, self.schedule.num_stages())?;
        ensure_float("latent", latent)?;
        let latent = self.options.project(latent.clone(), stage)?;
        Ok(SolverState::new(stage, latent, History::Empty))
    }

    fn resume(&self, retained: SolverState) -> Result<SolverState> {
        let stage = retained.stage();
        ensure_stage(stage, self.schedule.num_stages() + 1)?;
        ensure_float("latent", retained.latent())?;
        if let History::PrevX0 { .. } = retained.history() {
            return Err(SolverError::InvalidHistory {
                stage,
                reason: "flow Euler keeps no history, the state carries an x0",
            });
        }
        let latent = self.options.project(retained.latent().clone(), stage)?;
        Ok(SolverState::new(stage, latent, History::Empty))
    }

    /// The latent itself, in the state dtype.
    fn model_input(&self, state: &SolverState) -> Result<Tensor> {
        ensure_not_done(state, self.schedule.num_stages())?;
        Ok(state.latent().clone())
    }

    fn step(&self, state: &SolverState, model_output: &Tensor) -> Result<SolverState> {
        let k = state.stage();
        ensure_not_done(state, self.schedule.num_stages())?;
        self.options.check_output(model_output, state.latent(), k)?;
        let x = state.latent();
        let v = model_output.to_dtype(x.dtype())?;
        let next = (x + v.affine(self.deltas[k], 0.0)?)?;
        let next = self.options.project(next, k + 1)?;
        Ok(SolverState::new(k + 1, next, History::Empty))
    }
}
