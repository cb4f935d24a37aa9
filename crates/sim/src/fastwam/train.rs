//! Training the reacher Fast-WAM model on expert clips (candle autograd, AdamW, EMA).
//!
//! Fast-WAM's flow-matching target in both branches (spec §5): `x_σ = (1 − σ)·x₀ + σ·ε`, the
//! model predicts the velocity `v = ε − x₀` at `t = 1000·σ`, loss `‖v̂ − (ε − x₀)‖²` (mean).
//! - video: the clip's latent video `x₀ [C, T, H, W]` with frame 0 clean (the observation, t = 0
//!   rows, as at inference), the loss over frames ≥ 1;
//! - action (teacher-forced IDM order): the t = 0 prefill of the *clean* latent video gives
//!   every layer's K/V, the action expert denoises the clip's actions attending to them
//!   (gradients reach the video expert through the cache, as in the joint training forward).
//!
//! Timesteps: `σ = s·u / (1 + (s − 1)·u)` with `u ~ U(0, 1)` and the train shift s = 5 (the
//! scheduler's shifted map, drawn continuously; the spec does not record the official draw),
//! drawn per sample and independently for the two branches (per-sample time rows,
//! `step_per_sample` of both experts).
//! Initialisation adaLN-Zero-style: the block modulation tables, the time projections, the
//! cross-attention outputs (ungated in Wan blocks) and both heads start at zero, so every
//! block starts as the identity and both velocities at 0.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use wamachine_core::nn::KvCache;
use wamachine_core::SplitDit;
use wamachine_fastwam::{Config, FastWam, PrefillCache, StepInput};

use crate::clip_training::{noised, timesteps, LossPoint, Losses, RunReport, StepDraw};
use crate::clips::Demonstrations;
use crate::config::TaskConfig;
use crate::fastwam::spec::FastWamSpec;
use crate::tiny::train::TrainError;
use crate::training::{self, recipe, Init, Recipe, StepLosses};

recipe! {
    /// Settings of a training run.
    pub struct TrainConfig {
        /// Episodes `0..stats_episodes` whose frames fit the latent standardisation.
        pub stats_episodes: u64,
        /// Shift s of the training σ map.
        pub train_shift: f64,
        /// Weight of the action loss against the video loss.
        pub action_weight: f64,
    }
}

impl TrainConfig {
    /// The CPU recipe: 2000 episodes, batch 16.
    pub fn shipped() -> Self {
        Self {
            episodes: 2000,
            stats_episodes: 100,
            steps: 3000,
            batch: 16,
            lr: 5e-4,
            min_lr: 2e-5,
            warmup: 100,
            weight_decay: 0.01,
            grad_clip: 1.0,
            train_shift: 5.0,
            action_weight: 1.0,
            seed: 0,
            log_every: 50,
            ema_decay: 0.999,
            max_seconds: None,
            init: None,
        }
    }

    fn validate(&self) -> Result<(), TrainError> {
        if self.batch == 0 || self.steps == 0 || self.log_every == 0 || self.episodes == 0 {
            return Err(TrainError::Invalid("episodes, batch, steps and log_every must be > 0".into()));
        }
        if !(self.train_shift.is_finite() && self.train_shift > 0.0) {
            return Err(TrainError::Invalid(format!("train_shift {} must be finite and > 0", self.train_shift)));
        }
        Ok(())
    }

    /// `σ = s·u / (1 + (s − 1)·u)` of a uniform `u`.
    fn sigma(&self, u: f64) -> f64 {
        self.train_shift * u / (1.0 + (self.train_shift - 1.0) * u)
    }
}

/// What a run produced besides the weights.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainReport {
    pub task: TaskConfig,
    pub fastwam: FastWamSpec,
    pub train: TrainConfig,
    #[serde(flatten)]
    pub run: RunReport,
}

/// The initial value of a Fast-WAM parameter (module docs): norms 1 (affine-norm biases 0),
/// adaLN-Zero zeros, other biases 0, matrices `N(0, 2/(fan_in + fan_out))`.
fn init_rule(name: &str, dims: &[usize]) -> Init {
    let zero = name.ends_with(".modulation")
        || name.contains("time_projection.")
        || name.contains("cross_attn.o.")
        || name.contains(".head.");
    if name.contains("norm") && name.ends_with(".weight") {
        Init::Ones
    } else if zero || dims.len() < 2 {
        Init::Zeros
    } else {
        let (fan_out, fan_in) = (dims[0], dims[1..].iter().product::<usize>());
        Init::Normal { std: (2.0 / (fan_in + fan_out) as f64).sqrt() }
    }
}

/// A trainable model: the real [`FastWam`] built from a `VarMap` (official key names
/// `mot.mixtures.{video,action}.…`, `proprio_encoder.…`).
pub struct Trainable {
    pub varmap: VarMap,
    pub model: FastWam,
}

impl Trainable {
    pub fn new(cfg: &Config, device: &Device, seed: u64) -> candle_core::Result<Self> {
        let varmap = VarMap::new();
        let model = FastWam::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, device))?;
        training::initialize(&varmap, seed, init_rule)?;
        Ok(Self { varmap, model })
    }

    /// The flow-matching losses (module docs) of a step's draw: its batch at the per-sample
    /// `sigma_video` and `sigma_action`, noise `eps_video` like the video (its frame 0 unused)
    /// and `eps_action` like the actions. The noisy video's step and the clean video's prefill
    /// run as one video pass over the batch `[noisy ; clean]` (per-sample time rows: t = 0 for
    /// every clean token).
    pub fn losses(&self, draw: &StepDraw) -> candle_core::Result<Losses> {
        let StepDraw { batch, sigma_video, sigma_action, eps_video, eps_action } = draw;
        let x0 = &batch.video;
        let (b, _, t, h, w) = x0.dims5()?;
        let (video_dit, action_dit) = (self.model.video(), self.model.action());
        let context = self.model.context(&batch.text, &batch.proprio)?;
        // x_σ with the clean observation as frame 0, then the clean video for the prefill
        let noisy = noised(x0, eps_video, sigma_video)?;
        let noisy = Tensor::cat(&[&x0.narrow(2, 0, 1)?, &noisy.narrow(2, 1, t - 1)?], 2)?;
        let cond = self.model.video_condition(&Tensor::cat(&[&context, &context], 0)?, (t, h, w))?;
        let ts = Tensor::cat(&[&timesteps(sigma_video)?, &sigma_video.zeros_like()?], 0)?;
        let step = video_dit.step_per_sample(&ts, &cond)?;
        let (hidden, _) = video_dit.embed(&StepInput { latent: Tensor::cat(&[&noisy, x0], 0)?, t: 0.0 }, &cond)?;
        let (hidden, kv) = video_dit.blocks_with_kv(hidden, 0..video_dit.num_layers(), &step, &cond)?;
        let v = video_dit.output(hidden, &step, &cond)?.narrow(0, 0, b)?;
        let video = (v - (eps_video - x0)?)?.narrow(2, 1, t - 1)?.sqr()?.mean_all()?;
        // teacher-forced IDM: the actions attend to the prefill of the clean video
        let prefill = kv
            .iter()
            .map(|l| Ok(KvCache { k: l.k.narrow(0, b, b)?, v: l.v.narrow(0, b, b)? }))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let action_cond = self.model.action_condition(&context, PrefillCache::new(prefill))?;
        let a0 = &batch.actions;
        let noisy = noised(a0, eps_action, sigma_action)?;
        let step = action_dit.step_per_sample(&timesteps(sigma_action)?)?;
        let (hidden, _) = action_dit.embed(&StepInput { latent: noisy, t: 0.0 }, &action_cond)?;
        let hidden = action_dit.blocks(hidden, 0..action_dit.num_layers(), &step, &action_cond)?;
        let v = action_dit.output(hidden, &step, &action_cond)?;
        let action = (v - (eps_action - a0)?)?.sqr()?.mean_all()?;
        Ok(Losses { video, action })
    }
}

/// Trains a model (from `tc.init` or the initialisation); `progress` sees every loss-curve
/// point as it is made.
pub fn train(
    task: &TaskConfig,
    spec: &FastWamSpec,
    tc: &TrainConfig,
    device: &Device,
    mut progress: impl FnMut(&LossPoint),
) -> Result<(Trainable, TrainReport), TrainError> {
    spec.validate(task).map_err(TrainError::Invalid)?;
    tc.validate()?;
    let started = Instant::now();
    let cfg = spec.fastwam_config(task);
    let demos = Demonstrations::record(task, &spec.clip_layout(), tc.episodes, tc.stats_episodes)?;
    let mut model = Trainable::new(&cfg, device, tc.seed)?;
    if let Some(path) = &tc.init {
        model.varmap.load(path)?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0xfa57_0001);
    let mut curve = Vec::new();
    let end = training::optimize(
        &model.varmap,
        &[],
        &tc.optimization(),
        started,
        |_| Ok::<_, TrainError>(StepDraw::new(&mut rng, &demos, tc.batch, |rng| tc.sigma(rng.random()), device)?),
        |draw| {
            let Losses { video, action } = model.losses(draw)?;
            let loss = (&video + (&action * tc.action_weight)?)?;
            Ok::<_, TrainError>(StepLosses { loss, logged: [video, action] })
        },
        |p| {
            let point = LossPoint::new(&p, [1.0, tc.action_weight]);
            progress(&point);
            curve.push(point);
        },
    )?;
    let run = RunReport::new(&model.varmap, &demos, curve, end, started, device);
    let report = TrainReport { task: task.clone(), fastwam: spec.clone(), train: tc.clone(), run };
    Ok((model, report))
}
