//! RES 2nd-order multistep "2ab" in x0 form on a Karras σ schedule, float64 state
//! (Cosmos Policy §5; cosmos-predict2 `order2_fn`, `res_x0_rk2_step`, `reg_x0_euler_step`).

use std::sync::Arc;

use candle_core::{DType, Tensor};

use crate::error::{Result, SolverError};
use crate::schedule::{KarrasConfig, Schedule};
use crate::state::{
    ensure_float, ensure_not_done, ensure_same_shape, ensure_stage, History, PostStep, SolverState, StepOptions,
};
use crate::{Prediction, Solver};

/// Coefficients of the first-order update (no history), from σ_k to σ_{k+1}:
/// `x_{k+1} = ((σ_k − σ_{k+1})/σ_k)·x0_k + (σ_{k+1}/σ_k)·x_k`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FirstOrder {
    /// (σ_k − σ_{k+1}) / σ_k
    pub x0: f64,
    /// σ_{k+1} / σ_k
    pub x: f64,
}

impl FirstOrder {
    pub fn new(sigma: f64, sigma_next: f64) -> Self {
        Self { x0: (sigma - sigma_next) / sigma, x: sigma_next / sigma }
    }
}

/// Coefficients of the 2ab update from σ_k to σ_{k+1} with the previous prediction at σ_{k−1}.
/// With λ = −ln σ: `h = λ_{k+1} − λ_k`, `c2 = (λ_{k−1} − λ_k)/h` (negative),
/// `φ1 = (e^{−h} − 1)/(−h)`, `φ2 = (φ1 − 1)/(−h)`, `b1 = φ1 − φ2/c2`, `b2 = φ2/c2`, and
/// `x_{k+1} = e^{−h}·x_k + h·(b1·x0_k + b2·x0_{k−1})`. Evaluated in float64 in the official
/// order (`expm1` for φ1, `1/c2·φ2`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SecondOrder {
    pub h: f64,
    pub c2: f64,
    pub phi1: f64,
    pub phi2: f64,
    pub b1: f64,
    pub b2: f64,
    /// e^{−h} (= σ_{k+1}/σ_k up to rounding), the weight of x_k.
    pub decay: f64,
}

impl SecondOrder {
    pub fn new(sigma_prev: f64, sigma: f64, sigma_next: f64) -> Self {
        let (s, t, m) = (-sigma.ln(), -sigma_next.ln(), -sigma_prev.ln());
        let h = t - s;
        let c2 = (m - s) / h;
        let phi1 = (-h).exp_m1() / -h;
        let phi2 = (phi1 - 1.0) / -h;
        Self { h, c2, phi1, phi2, b1: phi1 - 1.0 / c2 * phi2, b2: 1.0 / c2 * phi2, decay: (-h).exp() }
    }
}

/// The Cosmos Policy sampler. The model output of every stage is an x0 prediction (the
/// rectified-flow-in-σ denoiser of the model crate); it is promoted to float64, the state is
/// float64, the model is fed its float32 view.
///
/// - stage k < n−1, no history: [`FirstOrder`] update to σ_{k+1};
/// - stage k < n−1 with `History::PrevX0`: [`SecondOrder`] update;
/// - stage n−1 (the clean call at σ_min): the x0 is the sample.
#[derive(Clone, Debug)]
pub struct ResMultistep {
    config: KarrasConfig,
    schedule: Schedule,
    options: StepOptions,
}

impl ResMultistep {
    pub fn new(config: KarrasConfig) -> Result<Self> {
        Ok(Self { config, schedule: config.schedule()?, options: StepOptions::default() })
    }

    /// The config this solver was built from.
    pub fn config(&self) -> &KarrasConfig {
        &self.config
    }

    /// Sets the post-step hook (see [`PostStep`]); Cosmos itself needs none.
    pub fn with_post_step(mut self, hook: impl PostStep + 'static) -> Self {
        self.options.set_post_step(Arc::new(hook));
        self
    }

    /// Turns the non-finite check of model outputs on (default) or off.
    pub fn with_finite_check(mut self, on: bool) -> Self {
        self.options.set_check_finite(on);
        self
    }

    fn to_state_dtype(what: &'static str, t: &Tensor) -> Result<Tensor> {
        ensure_float(what, t)?;
        Ok(t.to_dtype(DType::F64)?)
    }
}

impl Solver for ResMultistep {
    fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    fn prediction(&self) -> Prediction {
        Prediction::X0
    }

    fn start(&self, latent: &Tensor, stage: usize) -> Result<SolverState> {
        ensure_stage(stage, self.schedule.num_stages())?;
        let latent = Self::to_state_dtype("latent", latent)?;
        let latent = self.options.project(latent, stage)?;
        Ok(SolverState::new(stage, latent, History::Empty))
    }

    fn resume(&self, retained: SolverState) -> Result<SolverState> {
        let n = self.schedule.num_stages();
        let stage = retained.stage();
        ensure_stage(stage, n + 1)?;
        let latent = Self::to_state_dtype("latent", retained.latent())?;
        let history = match retained.history() {
            History::Empty => History::Empty,
            History::PrevX0 { x0, sigma } => {
                ensure_same_shape("history x0", x0, &latent)?;
                if stage < n && !(sigma.is_finite() && *sigma > self.schedule.sigma(stage)?) {
                    return Err(SolverError::InvalidHistory {
                        stage,
                        reason: "the previous σ must be finite and larger than the current σ",
                    });
                }
                History::PrevX0 { x0: Self::to_state_dtype("history x0", x0)?, sigma: *sigma }
            }
        };
        let latent = self.options.project(latent, stage)?;
        Ok(SolverState::new(stage, latent, history))
    }

    /// The float32 view of the float64 state.
    fn model_input(&self, state: &SolverState) -> Result<Tensor> {
        ensure_not_done(state, self.schedule.num_stages())?;
        Ok(state.latent().to_dtype(DType::F32)?)
    }

    fn step(&self, state: &SolverState, model_output: &Tensor) -> Result<SolverState> {
        let n = self.schedule.num_stages();
        let k = state.stage();
        ensure_not_done(state, n)?;
        self.options.check_output(model_output, state.latent(), k)?;
        let x0 = model_output.to_dtype(DType::F64)?;
        let x = state.latent();
        let (next, history) = if k + 1 == n {
            // Clean call: its x0 is the sample.
            (x0, History::Empty)
        } else {
            let (sigma, sigma_next) = (self.schedule.sigma(k)?, self.schedule.sigma(k + 1)?);
            let next = match state.history() {
                History::Empty => {
                    let c = FirstOrder::new(sigma, sigma_next);
                    (x0.affine(c.x0, 0.0)? + x.affine(c.x, 0.0)?)?
                }
                History::PrevX0 { x0: x0_prev, sigma: sigma_prev } => {
                    let c = SecondOrder::new(*sigma_prev, sigma, sigma_next);
                    let mix = (x0.affine(c.b1, 0.0)? + x0_prev.affine(c.b2, 0.0)?)?;
                    (x.affine(c.decay, 0.0)? + mix.affine(c.h, 0.0)?)?
                }
            };
            (next, History::PrevX0 { x0, sigma })
        };
        let next = self.options.project(next, k + 1)?;
        Ok(SolverState::new(k + 1, next, history))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_rel(got: f64, want: f64) {
        let rel = ((got - want) / want).abs();
        assert!(rel <= 1e-12, "got {got:?}, want {want:?} (rel {rel:e})");
    }

    /// Stage 1 of the Cosmos schedule: σ_0 = 80 → σ_1 = 42.29… → σ_2 = 20.97…. Reference numbers
    /// computed by hand as h = ln(σ_1/σ_2), c2 = (ln σ_1 − ln σ_0)/h, φ1 = (e^{−h} − 1)/(−h),
    /// φ2 = (φ1 − 1)/(−h), b1 = φ1 − φ2/c2, b2 = φ2/c2.
    #[test]
    fn second_order_coefficients() {
        let c = SecondOrder::new(80.0, 42.29112070739096, 20.97244866800536);
        assert_rel(c.h, 0.7013675435132785);
        assert_rel(c.c2, -0.9088665264121764);
        assert_rel(c.phi1, 0.7187292008913186);
        assert_rel(c.phi2, 0.4010319577945458);
        assert_rel(c.b1, 1.1599732627423494);
        assert_rel(c.b2, -0.44124406185103077);
        assert_rel(c.decay, 20.97244866800536 / 42.29112070739096);
        // consistency: b1 + b2 = φ1 (the x0 weights sum to the first-order weight)
        assert_rel(c.b1 + c.b2, c.phi1);
    }

    #[test]
    fn first_order_coefficients() {
        let c = FirstOrder::new(42.29112070739096, 20.97244866800536);
        assert_rel(c.x0, 0.5040933340804058);
        assert_rel(c.x, 0.49590666591959415);
        assert_rel(c.x0 + c.x, 1.0);
    }
}
