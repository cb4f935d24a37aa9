//! [`PixelModel`]: a model adapter of `crates/<model>` (which starts from latents and encoder
//! features) extended to the model-input observation — preprocessed images and normalized
//! state — by a [`Pipeline`] that runs the encoders in `condition` and the VAE decode of the
//! predicted frames in `forecast`. The engine drives it like any [`WamModel`]; the DiT calls are
//! delegated unchanged, so native and stateful runs see exactly the adapter's computation.

use std::ops::Range;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::{Device, Tensor};
use wamachine_core::Hidden;
use wamachine_solver::Solver;
use wamachine_stateful::{BranchSample, ModelResult, ModelSpec, Observation, ScoreInput, StepInput, WamModel};

/// The model-specific half of a [`PixelModel`].
pub trait Pipeline: Send + 'static {
    /// The adapter of the model crate.
    type Inner: WamModel;
    /// What the encode step keeps for the forecast (e.g. Cosmos's pre-injection latents).
    type Extra: Send + 'static;

    fn inner(&self) -> &Self::Inner;

    /// The observation fields the engine sees (model-input space).
    fn observation_fields(&self) -> Vec<wamachine_stateful::FieldSpec>;

    /// Model-input observation → the adapter's observation (VAE / VLM outputs) and extras.
    fn encode(&self, observation: &Observation) -> ModelResult<(Observation, Self::Extra)>;

    /// ψ: the predicted next model-input observation from the decoded predicted frames.
    fn forecast(
        &self,
        samples: &[BranchSample],
        extra: &Self::Extra,
        current: &Observation,
    ) -> ModelResult<Option<Observation>>;

    /// The OR consistency components of two model-input observations.
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>>;
}

/// Host-clock times of the stages outside the DiT, in ms (device synchronized before reading).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Encoders of real and predicted observations (VAE encode, VLM, state / context).
    pub encode_ms: f64,
    /// Number of `condition` calls.
    pub encodes: usize,
    /// Action readout: latent → action chunk, un-normalization.
    pub decode_ms: f64,
    /// VAE decode of the predicted frames for Observation Rebinding (ψ).
    pub forecast_ms: f64,
    pub forecasts: usize,
}

/// The condition of a [`PixelModel`]: the adapter's plus the pipeline's extras.
pub struct PixelCondition<C, E> {
    pub inner: C,
    pub extra: E,
}

/// A model adapter behind a [`Pipeline`].
pub struct PixelModel<P: Pipeline> {
    pipeline: P,
    spec: ModelSpec,
    times: Arc<Mutex<StageTimes>>,
}

impl<P: Pipeline> PixelModel<P> {
    pub fn new(pipeline: P) -> Self {
        let mut spec = pipeline.inner().spec().clone();
        spec.observation = pipeline.observation_fields();
        Self { pipeline, spec, times: Arc::default() }
    }

    pub fn pipeline(&self) -> &P {
        &self.pipeline
    }

    /// The shared stage clock (the policy takes and resets it around each replan).
    pub fn times(&self) -> Arc<Mutex<StageTimes>> {
        self.times.clone()
    }

    fn device(&self) -> &Device {
        &self.spec.device
    }

    fn timed<T>(&self, f: impl FnOnce() -> ModelResult<T>, add: impl FnOnce(&mut StageTimes, f64)) -> ModelResult<T> {
        let t0 = Instant::now();
        let out = f()?;
        self.device().synchronize()?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if let Ok(mut t) = self.times.lock() {
            add(&mut t, ms);
        }
        Ok(out)
    }
}

type Cond<P> = PixelCondition<<<P as Pipeline>::Inner as WamModel>::Condition, <P as Pipeline>::Extra>;

impl<P: Pipeline> WamModel for PixelModel<P> {
    type Condition = Cond<P>;
    type StepCtx = <P::Inner as WamModel>::StepCtx;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, observation: &Observation) -> ModelResult<Self::Condition> {
        self.timed(
            || {
                let (inner_obs, extra) = self.pipeline.encode(observation)?;
                let inner = self.pipeline.inner().condition(&inner_obs)?;
                Ok(PixelCondition { inner, extra })
            },
            |t, ms| {
                t.encode_ms += ms;
                t.encodes += 1;
            },
        )
    }

    fn solver(&self, branch: usize, track: usize, cond: &Self::Condition) -> ModelResult<Box<dyn Solver>> {
        self.pipeline.inner().solver(branch, track, &cond.inner)
    }

    fn fresh_latent(&self, branch: usize, track: usize, eps: &Tensor, sigma: f64) -> ModelResult<Tensor> {
        self.pipeline.inner().fresh_latent(branch, track, eps, sigma)
    }

    fn prepare_branch(&self, branch: usize, cond: &mut Self::Condition, earlier: &[BranchSample]) -> ModelResult<()> {
        self.pipeline.inner().prepare_branch(branch, &mut cond.inner, earlier)
    }

    fn embed(&self, branch: usize, input: &StepInput, cond: &Self::Condition) -> ModelResult<(Hidden, Self::StepCtx)> {
        self.pipeline.inner().embed(branch, input, &cond.inner)
    }

    fn blocks(
        &self,
        branch: usize,
        h: Hidden,
        layers: Range<usize>,
        ctx: &Self::StepCtx,
        cond: &Self::Condition,
    ) -> ModelResult<Hidden> {
        self.pipeline.inner().blocks(branch, h, layers, ctx, &cond.inner)
    }

    fn output(
        &self,
        branch: usize,
        h: Hidden,
        ctx: &Self::StepCtx,
        input: &StepInput,
        cond: &Self::Condition,
    ) -> ModelResult<Vec<Tensor>> {
        self.pipeline.inner().output(branch, h, ctx, input, &cond.inner)
    }

    fn readout(&self, samples: &[BranchSample], cond: &Self::Condition) -> ModelResult<Tensor> {
        self.timed(|| self.pipeline.inner().readout(samples, &cond.inner), |t, ms| t.decode_ms += ms)
    }

    fn forecast(
        &self,
        samples: &[BranchSample],
        cond: &Self::Condition,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        self.timed(
            || self.pipeline.forecast(samples, &cond.extra, current),
            |t, ms| {
                t.forecast_ms += ms;
                t.forecasts += 1;
            },
        )
    }

    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        self.pipeline.score_inputs(predicted, real)
    }
}
