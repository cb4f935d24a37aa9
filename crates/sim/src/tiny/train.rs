//! Training the tiny model on expert demonstrations (candle, AdamW).
//!
//! Target: the Cosmos rectified-flow denoiser in σ space (spec §4). Per sample, σ is drawn
//! log-normally (`ln σ ~ N(μ, s²)`, clamped to `[σ_lo, σ_hi]`), `x_σ = x0 + σ·ε`, the denoiser
//! predicts x0 with the conditioning frames replaced by the clean ones (latent injection of the
//! proprio into frame 1, the cameras into 2 and 3), and the loss is the velocity MSE over the
//! generated frames (action chunk, future proprio, future cameras, value):
//! `‖x̂0 − x0‖² / t²` with `t = σ/(1+σ)`, since `x̂0 − x0 = −t·(F − (ε − x0))`.
//! Weights are initialised DiT-style (adaLN-Zero: every modulation output, the time MLP's last
//! layer and the final projection start at zero, so each block starts as the identity).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use wamachine_core::SplitDit;
use wamachine_cosmos::{Config, CosmosDit, Denoiser, NoisyLatent};

use crate::config::TaskConfig;
use crate::controller::{Expert, SimError};
use crate::demo::{demonstrations, DemoConfig, Sample};
use crate::render::Frame;
use crate::tiny::spec::TinySpec;
use crate::training::{self, recipe, Init, Recipe, StepLosses};
use crate::world::{EpisodeSpec, Split, TaskObservation, CONTEXT_DIM, CONTEXT_TOKENS};
use wamachine_policy::dct::{DctCodec, LatentStats};

recipe! {
    /// Settings of a training run.
    pub struct TrainConfig {
        /// μ and s of `ln σ`.
        pub log_sigma_mean: f64,
        pub log_sigma_std: f64,
        /// σ clamp.
        pub sigma_lo: f64,
        pub sigma_hi: f64,
    }
}

/// Stages of the shipped recipe ([`TrainConfig::shipped_stage`]).
pub const SHIPPED_STAGES: usize = 5;

impl TrainConfig {
    /// Stage 1 of the shipped recipe (`models/tiny/README.md`), from the initialisation: sized
    /// to train in about 35 minutes on 2 shared CPU cores (≈ 1.4 s per step at batch 16 there).
    pub fn shipped() -> Self {
        Self {
            episodes: 3000,
            steps: 1500,
            batch: 16,
            lr: 1e-3,
            min_lr: 5e-5,
            warmup: 100,
            weight_decay: 0.01,
            grad_clip: 1.0,
            log_sigma_mean: 16f64.ln(),
            log_sigma_std: 1.0,
            sigma_lo: 3.0,
            sigma_hi: 100.0,
            seed: 0,
            log_every: 50,
            ema_decay: 0.999,
            max_seconds: None,
            init: None,
        }
    }

    /// Stage `k` (1-based) of the shipped recipe. Stages 2 and 3 continue from the previous
    /// stage's weights (`init`, set by the caller) with a fresh optimizer and batch order, batch
    /// 32 and a lower peak learning rate each time: 3000 steps at 5e-4 → 2e-5, then 3000 steps
    /// at 3e-4 → 1e-5 (≈ 0.6 s per step on one CPU thread). Stages 4 and 5 draw from
    /// demonstrations of 20,000 train-split episodes (the first 3000 are stage 1–3's, so the
    /// latent statistics are unchanged): stage 4 is 2000 steps at batch 128, 3e-4 → 1e-5 (a GPU
    /// stage, `--device cuda`); stage 5 3000 steps at batch 32, 1.5e-4 → 5e-6.
    pub fn shipped_stage(k: usize) -> Option<Self> {
        let stage1 = Self::shipped();
        let continued =
            |steps, lr, min_lr, warmup, seed| Self { steps, batch: 32, lr, min_lr, warmup, seed, ..stage1.clone() };
        match k {
            1 => Some(stage1.clone()),
            2 => Some(continued(3000, 5e-4, 2e-5, 100, 1)),
            3 => Some(continued(3000, 3e-4, 1e-5, 50, 2)),
            4 => Some(Self { episodes: 20_000, batch: 128, ..continued(2000, 3e-4, 1e-5, 200, 3) }),
            5 => Some(Self { episodes: 20_000, ..continued(3000, 1.5e-4, 5e-6, 100, 4) }),
            _ => None,
        }
    }
}

/// One point of the loss curve: mean loss over the last `log_every` steps.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossPoint {
    pub step: usize,
    pub loss: f64,
    /// Mean squared error of the action chunk read out of the x0 prediction (tile average),
    /// σ as drawn.
    pub action_mse: f64,
    pub lr: f64,
    pub seconds: f64,
}

/// What a run produced besides the weights.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainReport {
    pub task: TaskConfig,
    pub tiny: TinySpec,
    pub train: TrainConfig,
    pub parameters: usize,
    pub samples: usize,
    pub demo_success_rate: f64,
    /// The image-latent standardisation fitted on the demonstration images.
    pub stats: LatentStats,
    pub curve: Vec<LossPoint>,
    /// Steps actually run (fewer than `train.steps` only when `max_seconds` stopped it).
    pub steps_done: usize,
    pub seconds: f64,
    pub threads: usize,
    /// Where it trained (`cpu`, `cuda:0`); stages 1–3 predate the field and ran on the CPU.
    #[serde(default = "cpu_device")]
    pub device: String,
    /// Whether the steps after the first replayed one captured CUDA graph (false in the
    /// stages that predate the field).
    #[serde(default)]
    pub captured_step: bool,
}

fn cpu_device() -> String {
    "cpu".into()
}

/// The training log of a checkpoint directory ([`training::read_log`]): one report per stage.
pub fn read_train_log(dir: &std::path::Path) -> Result<Vec<TrainReport>, TrainError> {
    training::read_log(dir).map_err(TrainError::Invalid)
}

/// A demonstration sample with 8-bit images (a quarter of the memory).
struct Compact {
    images: [Vec<u8>; 4],
    sample: Sample,
}

fn quantize(img: &Frame) -> Vec<u8> {
    img.to_u8()
}

fn dequantize(size: usize, bytes: &[u8]) -> Frame {
    Frame::from_chw(size, bytes.iter().map(|&b| b as f32 / 255.0).collect()).expect("3·S·S bytes")
}

impl Compact {
    fn new(mut s: Sample) -> Self {
        let images = [
            quantize(&s.observation.image),
            quantize(&s.observation.wrist),
            quantize(&s.future.image),
            quantize(&s.future.wrist),
        ];
        let empty = Frame::filled(0, [0.0; 3]);
        for img in [&mut s.observation.image, &mut s.observation.wrist, &mut s.future.image, &mut s.future.wrist] {
            *img = empty.clone();
        }
        Self { images, sample: s }
    }

    fn expand(&self, size: usize) -> Sample {
        let mut s = self.sample.clone();
        let img = |k: usize| dequantize(size, &self.images[k]);
        s.observation = TaskObservation { image: img(0), wrist: img(1), ..s.observation };
        s.future = TaskObservation { image: img(2), wrist: img(3), ..s.future };
        s
    }
}

/// Initialises every variable of a freshly built model in place (module docs).
pub fn initialize(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    training::initialize(varmap, seed, |name, dims| {
        let zero = name.contains("adaln_modulation") && name.ends_with(".2.weight")
            || name.ends_with("t_embedder.1.linear_2.weight")
            || name.ends_with("final_layer.linear.weight");
        if name.ends_with("norm.weight") {
            Init::Ones
        } else if zero {
            Init::Zeros
        } else {
            // Xavier-uniform-like normal: std = sqrt(2 / (fan_in + fan_out)).
            let (fan_out, fan_in) = (dims[0], dims.get(1).copied().unwrap_or(1));
            Init::Normal { std: (2.0 / (fan_in + fan_out) as f64).sqrt() }
        }
    })
}

/// A trainable model: the Cosmos DiT built from a `VarMap` (keys `net.…`, as the official
/// checkpoint), wrapped in its denoiser.
pub struct Trainable {
    pub varmap: VarMap,
    pub denoiser: Denoiser,
    pub cfg: Config,
}

impl Trainable {
    pub fn new(cfg: &Config, device: &Device, seed: u64) -> candle_core::Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let dit = CosmosDit::new(cfg, vb.pp("net"))?;
        initialize(&varmap, seed)?;
        Ok(Self { varmap, denoiser: Denoiser::new(dit), cfg: cfg.clone() })
    }

    pub fn parameters(&self) -> usize {
        self.varmap.all_vars().iter().map(|v| v.elem_count()).sum()
    }

    /// The per-sample losses `[B]` (the denoising MSE over the generated frames, weighted by
    /// `((1 + σ)/σ)²`) and the squared error of the read-out action chunk `[B]` of a step's batch.
    pub fn losses(&self, batch: &StepBatch) -> candle_core::Result<(Tensor, Tensor)> {
        let StepBatch { x0, text, sigma, weight, eps } = batch;
        let b = sigma.elem_count();
        let x_sigma = (x0 + eps.broadcast_mul(&sigma.reshape((b, 1, 1, 1, 1))?)?)?;
        let cond = self.denoiser.prepare(text, x0, None)?;
        let noisy = NoisyLatent { x: x_sigma, sigma: sigma.clone() };
        let pred = self.denoiser.forward(&noisy, &cond)?;
        let l = &self.cfg.layout;
        let first = l.conditioning_frames;
        let generated = l.latent_frames - first;
        let err = (&pred - x0)?.narrow(2, first, generated)?.sqr()?;
        let per_sample = err.flatten_from(1)?.mean(1)?;
        let loss = (per_sample * weight)?;
        // The action chunk as the policy reads it (tile average) vs the demonstrated one.
        let action = (l.read_actions(&pred.detach())? - l.read_actions(x0)?)?.sqr()?.flatten_from(1)?.mean(1)?;
        Ok((loss, action))
    }
}

/// One training step's batch on the device: the clean latents `x0 [B, C, T, H, W]`, the text
/// `[B, M, Dc]`, σ per sample `[B]` with its loss weight `((1 + σ)/σ)²` `[B]` (both computed in
/// f64, rounded to f32), and the noise `eps` like `x0`. A captured step reads it from buffers.
pub struct StepBatch {
    pub x0: Tensor,
    pub text: Tensor,
    pub sigma: Tensor,
    pub weight: Tensor,
    pub eps: Tensor,
}

impl StepBatch {
    pub fn new(x0: Tensor, text: Tensor, sigma: &[f64], eps: Tensor) -> candle_core::Result<Self> {
        let device = x0.device();
        let s32: Vec<f32> = sigma.iter().map(|&s| s as f32).collect();
        let weight: Vec<f32> = sigma.iter().map(|&s| ((1.0 + s) / s).powi(2) as f32).collect();
        let (sigma, weight) = (Tensor::new(s32.as_slice(), device)?, Tensor::new(weight.as_slice(), device)?);
        Ok(Self { x0, text, sigma, weight, eps })
    }
}

#[cfg(feature = "cuda")]
impl wamachine_core::graphs::GraphInput for StepBatch {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![&self.x0, &self.text, &self.sigma, &self.weight, &self.eps]
    }

    fn deep_copy(&self) -> candle_core::Result<Self> {
        use wamachine_core::graphs::fresh;
        Ok(Self {
            x0: fresh(&self.x0)?,
            text: fresh(&self.text)?,
            sigma: fresh(&self.sigma)?,
            weight: fresh(&self.weight)?,
            eps: fresh(&self.eps)?,
        })
    }
}

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    #[error("{0}")]
    Invalid(String),
}

/// The clean training latent x0 `[C, T, H, W]` of a demonstration sample: its conditioning
/// frames as the inference condition builds them ([`DctCodec::conditioning`]), and the targets
/// of every generated frame (actions, future proprio, future images, value mapped to [−1, 1] by
/// `2v − 1`).
pub fn training_target(codec: &DctCodec, sample: &Sample) -> Vec<f32> {
    let l = codec.layout();
    let o = &sample.observation;
    let mut buf = codec.conditioning(
        &o.proprio,
        &codec.encode_image(&o.wrist.to_image()),
        &codec.encode_image(&o.image.to_image()),
    );
    for t in l.conditioning_frames..l.latent_frames {
        codec.put_blank(&mut buf, t);
    }
    let actions: Vec<f32> = sample.actions.iter().flatten().copied().collect();
    codec.put_vector(&mut buf, l.action_frame, &actions);
    if let Some(t) = l.future_proprio_frame {
        codec.put_vector(&mut buf, t, &sample.future.proprio);
    }
    if let Some(t) = l.future_wrist_frame {
        codec.put_image(&mut buf, t, &sample.future.wrist.to_image());
    }
    if let Some(t) = l.future_primary_frame {
        codec.put_image(&mut buf, t, &sample.future.image.to_image());
    }
    if let Some(t) = l.value_frame {
        codec.put_vector(&mut buf, t, &[2.0 * sample.value - 1.0]);
    }
    buf
}

/// A batch `[B, C, T, H, W]` of sample buffers.
pub fn batch(codec: &DctCodec, buffers: &[&[f32]], device: &Device) -> candle_core::Result<Tensor> {
    Tensor::from_vec(buffers.concat(), codec.shape(buffers.len()), device)
}

/// One training batch on the host: the clean latents and text of `batch` random demonstration
/// samples, σ per sample (log-normal, clamped) and the noise ε.
struct HostBatch {
    x0: Vec<f32>,
    text: Vec<f32>,
    sigma: Vec<f64>,
    eps: Vec<f32>,
}

impl HostBatch {
    /// Draws the samples, σ and ε from `rng` in that order; the samples' latents are encoded in
    /// parallel.
    fn draw(rng: &mut ChaCha8Rng, data: &[Compact], codec: &DctCodec, task: &TaskConfig, tc: &TrainConfig) -> Self {
        let picks: Vec<usize> = (0..tc.batch).map(|_| rng.random_range(0..data.len())).collect();
        let encoded: Vec<(Vec<f32>, Vec<f32>)> = picks
            .par_iter()
            .map(|&i| {
                let s = data[i].expand(task.image_size);
                (training_target(codec, &s), s.observation.goal.context_tokens())
            })
            .collect();
        let (x0, text): (Vec<Vec<f32>>, Vec<Vec<f32>>) = encoded.into_iter().unzip();
        let sigma = (0..tc.batch)
            .map(|_| {
                let z: f64 = rng.sample(StandardNormal);
                (tc.log_sigma_mean + tc.log_sigma_std * z).exp().clamp(tc.sigma_lo, tc.sigma_hi)
            })
            .collect();
        let eps = (0..tc.batch * codec.sample_len()).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
        Self { x0: x0.concat(), text: text.concat(), sigma, eps }
    }
}

/// Trains a model from scratch; `progress` sees every loss-curve point as it is made.
pub fn train(
    task: &TaskConfig,
    tiny: &TinySpec,
    tc: &TrainConfig,
    device: &Device,
    mut progress: impl FnMut(&LossPoint),
) -> Result<(Trainable, TrainReport), TrainError> {
    tiny.validate(task).map_err(TrainError::Invalid)?;
    if tc.batch == 0 || tc.steps == 0 || tc.log_every == 0 {
        return Err(TrainError::Invalid("batch, steps and log_every must be > 0".into()));
    }
    let started = Instant::now();
    let cfg = tiny.cosmos_config(task);
    let specs = EpisodeSpec::range(Split::Train, 0, tc.episodes);
    let (samples, outcomes) = demonstrations(task, &DemoConfig::default(), &specs, &mut Expert::default())?;
    let demo_success_rate = outcomes.iter().filter(|o| o.success).count() as f64 / outcomes.len().max(1) as f64;
    let images: Vec<_> = samples
        .iter()
        .take(4000)
        .flat_map(|s| [s.observation.image.to_image(), s.observation.wrist.to_image()])
        .collect();
    let stats = LatentStats::fit(tiny.block, tiny.dct_max_order, task.image_size, &images);
    let codec = DctCodec::new(&cfg, tiny.block, tiny.dct_max_order, task.image_size, stats.clone())
        .map_err(|e| TrainError::Invalid(e.to_string()))?;
    let data: Vec<Compact> = samples.into_iter().map(Compact::new).collect();
    if data.is_empty() {
        return Err(TrainError::Invalid("no demonstration samples".into()));
    }

    let mut model = Trainable::new(&cfg, device, tc.seed)?;
    if let Some(path) = &tc.init {
        model.varmap.load(path)?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0x7124_0001);
    let mut curve = Vec::new();
    let shape = codec.shape(tc.batch);
    // The host prepares the next batches while the device trains on this one.
    let (sender, batches) = std::sync::mpsc::sync_channel::<HostBatch>(2);
    let end = std::thread::scope(|scope| {
        scope.spawn(|| {
            for _ in 0..tc.steps {
                if sender.send(HostBatch::draw(&mut rng, &data, &codec, task, tc)).is_err() {
                    break; // the loop stopped early
                }
            }
        });
        training::optimize(
            &model.varmap,
            &[],
            &tc.optimization(),
            started,
            |_| {
                let b = batches.recv().map_err(|_| TrainError::Invalid("the batch producer stopped".into()))?;
                let x0 = Tensor::from_vec(b.x0, shape, device)?;
                let text = Tensor::from_vec(b.text, (tc.batch, CONTEXT_TOKENS, CONTEXT_DIM), device)?;
                let eps = Tensor::from_vec(b.eps, shape, device)?;
                Ok::<_, TrainError>(StepBatch::new(x0, text, &b.sigma, eps)?)
            },
            |batch| {
                let (losses, action) = model.losses(batch)?;
                let loss = losses.mean_all()?;
                Ok::<_, TrainError>(StepLosses { loss: loss.clone(), logged: [loss, action.mean_all()?] })
            },
            |p| {
                let [loss, action_mse] = p.means;
                let point = LossPoint { step: p.step, loss, action_mse, lr: p.lr, seconds: p.seconds };
                progress(&point);
                curve.push(point);
            },
        )
    })?;
    let report = TrainReport {
        task: task.clone(),
        tiny: tiny.clone(),
        train: tc.clone(),
        parameters: model.parameters(),
        samples: data.len(),
        demo_success_rate,
        stats,
        curve,
        steps_done: end.steps_done,
        seconds: started.elapsed().as_secs_f64(),
        threads: candle_core::utils::get_num_threads(),
        device: wamachine_core::device::name(device),
        captured_step: end.captured,
    };
    Ok((model, report))
}
