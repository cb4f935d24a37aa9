//! What the trainings of the video-and-action models (Fast-WAM, Motus) on clips share: one
//! step's draws of clips and noise ([`StepDraw`]), the flow-matching interpolation ([`noised`]),
//! the two losses and their curve ([`Losses`], [`LossPoint`]), and a run's report
//! ([`RunReport`]). The models' losses and σ draws are their own (`crate::fastwam::train`,
//! `crate::motus::train`).

use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use wamachine_policy::dct::LatentStats;

use crate::clips::{ClipBatch, Demonstrations};
use crate::training::{CurvePoint, LoopEnd};

/// One training step's draws, in this order from one rng: `batch` clips, each uniform over every
/// clip; σ of the video, then of the actions, one per sample; the noise ε like the video, then
/// like the actions. All of it is on the device (σ as `[B]` f64): a captured step reads it from
/// buffers.
pub struct StepDraw {
    pub batch: ClipBatch,
    pub sigma_video: Tensor,
    pub sigma_action: Tensor,
    pub eps_video: Tensor,
    pub eps_action: Tensor,
}

impl StepDraw {
    /// Draws a step's batch of `batch` clips of `demos` on `device`; `sigma` draws one σ.
    pub fn new(
        rng: &mut ChaCha8Rng,
        demos: &Demonstrations,
        batch: usize,
        mut sigma: impl FnMut(&mut ChaCha8Rng) -> f64,
        device: &Device,
    ) -> candle_core::Result<Self> {
        let clips = demos.clips();
        let picks: Vec<(usize, usize)> = (0..batch).map(|_| clips[rng.random_range(0..clips.len())]).collect();
        let clip_batch = demos.batch(&picks, device)?;
        let sigma_video: Vec<f64> = (0..batch).map(|_| sigma(rng)).collect();
        let sigma_action: Vec<f64> = (0..batch).map(|_| sigma(rng)).collect();
        let eps_video = standard_normal(rng, clip_batch.video.dims(), device)?;
        let eps_action = standard_normal(rng, clip_batch.actions.dims(), device)?;
        Self::from_parts(clip_batch, &sigma_video, &sigma_action, eps_video, eps_action)
    }

    /// The draw of these σ (one per sample) and noises.
    pub fn from_parts(
        batch: ClipBatch,
        sigma_video: &[f64],
        sigma_action: &[f64],
        eps_video: Tensor,
        eps_action: Tensor,
    ) -> candle_core::Result<Self> {
        let device = batch.video.device();
        let (sigma_video, sigma_action) = (Tensor::new(sigma_video, device)?, Tensor::new(sigma_action, device)?);
        Ok(Self { batch, sigma_video, sigma_action, eps_video, eps_action })
    }
}

#[cfg(feature = "cuda")]
impl wamachine_core::graphs::GraphInput for StepDraw {
    fn tensors(&self) -> Vec<&Tensor> {
        let ClipBatch { video, text, proprio, actions } = &self.batch;
        vec![video, text, proprio, actions, &self.sigma_video, &self.sigma_action, &self.eps_video, &self.eps_action]
    }

    fn deep_copy(&self) -> candle_core::Result<Self> {
        use wamachine_core::graphs::fresh;
        let ClipBatch { video, text, proprio, actions } = &self.batch;
        Ok(Self {
            batch: ClipBatch {
                video: fresh(video)?,
                text: fresh(text)?,
                proprio: fresh(proprio)?,
                actions: fresh(actions)?,
            },
            sigma_video: fresh(&self.sigma_video)?,
            sigma_action: fresh(&self.sigma_action)?,
            eps_video: fresh(&self.eps_video)?,
            eps_action: fresh(&self.eps_action)?,
        })
    }
}

/// A tensor of `shape` of `N(0, 1)` draws from `rng`, row-major.
fn standard_normal(rng: &mut ChaCha8Rng, shape: &[usize], device: &Device) -> candle_core::Result<Tensor> {
    let v: Vec<f32> = (0..shape.iter().product()).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
    Tensor::from_vec(v, shape, device)
}

/// The flow-matching interpolation `x_σ = (1 − σ)·x₀ + σ·ε` of a batch `x0 [B, …]` and its noise
/// `eps`, σ per sample (`sigma [B]`, f64, rounded to f32).
pub fn noised(x0: &Tensor, eps: &Tensor, sigma: &Tensor) -> candle_core::Result<Tensor> {
    let mut shape = vec![1; x0.rank()];
    shape[0] = sigma.elem_count();
    let sigma = sigma.to_dtype(candle_core::DType::F32)?.reshape(shape)?;
    x0.broadcast_mul(&(1.0 - &sigma)?)? + eps.broadcast_mul(&sigma)?
}

/// The timesteps `t = 1000·σ` (f64) of per-sample σ.
pub fn timesteps(sigma: &Tensor) -> candle_core::Result<Tensor> {
    sigma.affine(1000.0, 0.0)
}

/// The mean losses of a batch.
pub struct Losses {
    pub video: Tensor,
    pub action: Tensor,
}

/// One point of the loss curve: means over the last `log_every` steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    pub step: usize,
    /// `video_weight·video + action_weight·action` (Fast-WAM's video weight is 1).
    pub loss: f64,
    pub video: f64,
    pub action: f64,
    pub lr: f64,
    pub seconds: f64,
}

impl LossPoint {
    /// The point of the loop's `[video, action]` means, the loss weighted by `[video, action]`.
    pub fn new(p: &CurvePoint<2>, weights: [f64; 2]) -> Self {
        let [video, action] = p.means;
        let loss = weights[0] * video + weights[1] * action;
        Self { step: p.step, loss, video, action, lr: p.lr, seconds: p.seconds }
    }
}

/// What every run of a video-and-action trainer reports besides its task, spec and recipe (the
/// rest of the model's `TrainReport`, in the same JSON object).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunReport {
    pub parameters: usize,
    pub clips: usize,
    pub demo_success_rate: f64,
    /// The image-latent standardisation fitted on the demonstration frames.
    pub stats: LatentStats,
    pub curve: Vec<LossPoint>,
    /// Steps actually run (fewer than `train.steps` only when `max_seconds` stopped it).
    pub steps_done: usize,
    pub seconds: f64,
    /// Mean seconds per step after the first (the first includes the lazy allocations).
    pub seconds_per_step: f64,
    pub threads: usize,
    pub device: String,
    /// Whether the steps after the first replayed one captured CUDA graph (false in the
    /// stages that predate the field).
    #[serde(default)]
    pub captured_step: bool,
}

impl RunReport {
    /// The report of the model of `varmap` trained on `demos` on `device`, its loop `started`
    /// and ended at `end` with `curve`.
    pub fn new(
        varmap: &VarMap,
        demos: &Demonstrations,
        curve: Vec<LossPoint>,
        end: LoopEnd,
        started: Instant,
        device: &Device,
    ) -> Self {
        Self {
            parameters: varmap.all_vars().iter().map(|v| v.elem_count()).sum(),
            clips: demos.clips().len(),
            demo_success_rate: demos.success_rate(),
            stats: demos.code().stats().clone(),
            curve,
            steps_done: end.steps_done,
            seconds: started.elapsed().as_secs_f64(),
            seconds_per_step: end.seconds_per_step,
            threads: candle_core::utils::get_num_threads(),
            device: wamachine_core::device::name(device),
            captured_step: end.captured,
        }
    }
}
