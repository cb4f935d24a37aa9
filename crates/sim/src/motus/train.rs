//! Training the reacher Motus model on expert clips (candle autograd, AdamW, EMA).
//!
//! Motus's joint flow matching (the official `Motus.training_step`), both branches in one network
//! call through the coupled groups, `x_σ = (1 − σ)·x₀ + σ·ε`, velocity target `ε − x₀`:
//! - video: the clip's latent video `x₀ [C, T, H, W]`, frame 0 teacher-forced (replaced by the
//!   clean observation latent c0, as at inference); target and prediction have frame 0 zeroed,
//!   and the loss is the mean over every entry (frame 0's zeros included, as the official MSE
//!   over the whole tensor): `Σ_{f ≥ 1} ‖v̂_f − (ε_f − x₀_f)‖² / (C·T·H·W)`;
//! - action: the clip's 16 actions noised at their own σ_a, the state token clean; target
//!   `ε_a − a₀` on the action rows of the decoder (state and registers dropped); loss the mean;
//! - the video time input `t_v = 1000·σ_v` for every video token (frame 0 included), `t_a =
//!   1000·σ_a` for every action-stream token; the und stream reads the frozen features of (goal
//!   text, c0) ([`wamachine_policy::LatentVlm`], standing in for Qwen3-VL, frozen as the VLM is)
//!   through the trained `vlm_adapter`;
//! - total `w_v·video + w_a·action` (1 and 1, as `configs/robotwin.yaml`).
//!
//! Timesteps (the official training scheduler, `FlowMatchScheduler(shift = 5, sigma_min = 0,
//! extra_one_step = True)` over 1000 steps): per sample and independently for the two branches,
//! `k ~ U{0, …, N−1}`, `u = 1 − k/N`, `σ = s·u / (1 + (s − 1)·u)` (per-sample time rows,
//! `Motus::step_per_sample`).
//!
//! Initialisation, as the official modules initialise themselves ([`init_rule`]): linears and
//! the patch embedding Xavier (here a normal of the Xavier variance), biases 0; the video
//! expert's text and time embeddings `N(0, 0.02²)`, its head 0, block and head modulation tables
//! `N(0, 1/D)` (Wan); the action expert's `wan_action_qkv` `N(0, 1/(D_a·d))`, modulation
//! tables `N(0, 1/D_a)`, registers `N(0, 0.02²)`, time embedding `N(0, 0.02²)`, decoder head 0;
//! the und expert's `wan_und_qkv` `N(0, 1/(D_u·d))`; norm weights 1.
//! `action_expert.input_encoder.pos_embedding` is Motus's fixed sin/cos buffer (spec §4.2): it
//! holds the table and is not trained.

use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use wamachine_core::SplitDit;
use wamachine_motus::{Config, Motus, MotusInput, VlmFeatures};
use wamachine_policy::LatentVlm;

use crate::clip_training::{noised, timesteps, LossPoint, Losses, RunReport, StepDraw};
use crate::clips::{ClipBatch, Demonstrations};
use crate::config::TaskConfig;
use crate::motus::spec::MotusSpec;
use crate::tiny::train::TrainError;
use crate::training::{self, recipe, Init, Recipe, StepLosses};

/// The key of Motus's fixed positional table (a buffer in the official model).
pub const POS_EMBEDDING: &str = "action_expert.input_encoder.pos_embedding";

recipe! {
    /// Settings of a training run.
    pub struct TrainConfig {
        /// Episodes `0..stats_episodes` whose frames fit the latent standardisation.
        pub stats_episodes: u64,
        /// Shift s of the training σ table.
        pub train_shift: f64,
        /// Steps N of the training σ table.
        pub train_timesteps: usize,
        /// Weights of the video and the action loss.
        pub video_weight: f64,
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
            train_timesteps: 1000,
            video_weight: 1.0,
            action_weight: 1.0,
            seed: 0,
            log_every: 50,
            ema_decay: 0.999,
            max_seconds: None,
            init: None,
        }
    }

    fn validate(&self) -> Result<(), TrainError> {
        if self.batch == 0 || self.steps == 0 || self.log_every == 0 || self.episodes == 0 || self.train_timesteps == 0
        {
            return Err(TrainError::Invalid(
                "episodes, batch, steps, log_every and train_timesteps must be > 0".into(),
            ));
        }
        if !(self.train_shift.is_finite() && self.train_shift > 0.0) {
            return Err(TrainError::Invalid(format!("train_shift {} must be finite and > 0", self.train_shift)));
        }
        for (name, w) in [("video_weight", self.video_weight), ("action_weight", self.action_weight)] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(TrainError::Invalid(format!("{name} {w} must be finite and ≥ 0")));
            }
        }
        Ok(())
    }

    /// σ of entry k of the training table: `u = 1 − k/N`, `σ = s·u / (1 + (s − 1)·u)`.
    pub fn sigma(&self, k: usize) -> f64 {
        let u = 1.0 - k as f64 / self.train_timesteps as f64;
        self.train_shift * u / (1.0 + (self.train_shift - 1.0) * u)
    }
}

/// What a run produced besides the weights.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainReport {
    pub task: TaskConfig,
    pub motus: MotusSpec,
    pub train: TrainConfig,
    #[serde(flatten)]
    pub run: RunReport,
}

/// The initial value of a Motus parameter (module docs).
pub fn init_rule(name: &str, dims: &[usize]) -> Init {
    let normal = |variance: f64| Init::Normal { std: variance.sqrt() };
    let last = dims.last().copied().unwrap_or(1);
    if ["norm_q.weight", "norm_k.weight", "norm3.weight"].iter().any(|n| name.ends_with(n)) {
        Init::Ones
    } else if name.ends_with(".bias") || name.contains(".head.head.") || name.contains(".action_head.0.") {
        Init::Zeros
    } else if name == POS_EMBEDDING {
        // the table is written by `Trainable::new`
        Init::Zeros
    } else if name.ends_with("modulation") {
        normal(1.0 / last as f64)
    } else if name.ends_with("_qkv") {
        // [3, heads, D_e, d]
        normal(1.0 / (dims[2] * dims[3]) as f64)
    } else if name.ends_with("registers") || name.contains("text_embedding.") || name.contains("time_embedding.") {
        normal(0.02 * 0.02)
    } else {
        let (fan_out, fan_in) = (dims[0], dims[1..].iter().product::<usize>());
        normal(2.0 / (fan_in + fan_out) as f64)
    }
}

/// Motus's positional table `[1, P, D]` (spec §4.2): row p = `[sin(p·ω) | cos(p·ω)]`,
/// `ω_k = 10000^(−k/(D/2))`, computed in f64.
pub fn pos_table(rows: usize, dim: usize, device: &Device) -> candle_core::Result<Tensor> {
    let half = dim / 2;
    let mut v = Vec::with_capacity(rows * dim);
    for p in 0..rows {
        let angle = |k: usize| p as f64 * 10000f64.powf(-(k as f64) / half as f64);
        v.extend((0..half).map(|k| angle(k).sin() as f32));
        v.extend((0..half).map(|k| angle(k).cos() as f32));
    }
    Tensor::from_vec(v, (1, rows, dim), device)
}

/// A trainable model: the real [`Motus`] built from a `VarMap` (official key names
/// `video_model.wan_model.…`, `action_expert.…`, `und_expert.…`).
pub struct Trainable {
    pub varmap: VarMap,
    pub model: Motus,
}

impl Trainable {
    pub fn new(cfg: &Config, device: &Device, seed: u64) -> candle_core::Result<Self> {
        let varmap = VarMap::new();
        let model = Motus::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, device))?;
        training::initialize(&varmap, seed, init_rule)?;
        let a = &cfg.action;
        let pos = varmap.data().lock().expect("varmap lock")[POS_EMBEDDING].clone();
        pos.set(&pos_table(a.pos_len(), a.dim, device)?)?;
        Ok(Self { varmap, model })
    }

    /// The joint flow-matching losses (module docs) of a step's draw with und features `vlm`:
    /// its batch at the per-sample `sigma_video` and `sigma_action`, noise `eps_video` like the
    /// video (its frame 0 unused) and `eps_action` like the actions; one network call over the
    /// batch.
    pub fn losses(&self, draw: &StepDraw, vlm: &VlmFeatures) -> candle_core::Result<Losses> {
        let StepDraw { batch, sigma_video, sigma_action, eps_video, eps_action } = draw;
        let (x0, a0) = (&batch.video, &batch.actions);
        let t = x0.dim(2)?;
        // x_σ with the clean observation latent as frame 0 (teacher forcing)
        let c0 = x0.narrow(2, 0, 1)?;
        let video = noised(x0, eps_video, sigma_video)?;
        let video = Tensor::cat(&[&c0, &video.narrow(2, 1, t - 1)?], 2)?;
        let action = noised(a0, eps_action, sigma_action)?;
        let text = Arc::new(self.model.text_context(&batch.text)?);
        let cond = self.model.condition(vlm, text, &batch.proprio, &c0, t)?;
        let (h, _) = self.model.embed(&MotusInput { video, action, t_video: 0.0, t_action: 0.0 }, &cond)?;
        let step = self.model.step_per_sample(&timesteps(sigma_video)?, &timesteps(sigma_action)?)?;
        let h = self.model.blocks(h, 0..self.model.num_layers(), &step, &cond)?;
        let out = self.model.output(h, &step, &cond)?;
        // frame 0 of prediction and target zeroed: its entries count as zeros in the mean
        let err = (out.video - (eps_video - x0)?)?.narrow(2, 1, t - 1)?;
        let video = (err.sqr()?.sum_all()? / x0.elem_count() as f64)?;
        let action = (out.action - (eps_action - a0)?)?.sqr()?.mean_all()?;
        Ok(Losses { video, action })
    }
}

/// The und features of a batch: the stand-in's features of its text and of its clips' frame 0.
pub fn batch_features(vlm: &LatentVlm, batch: &ClipBatch) -> Result<VlmFeatures, TrainError> {
    let features =
        vlm.features(&batch.text, &batch.video.narrow(2, 0, 1)?).map_err(|e| TrainError::Invalid(e.to_string()))?;
    Ok(VlmFeatures::new(features)?)
}

/// Trains a model (from `tc.init` or the initialisation); `progress` sees every loss-curve
/// point as it is made.
pub fn train(
    task: &TaskConfig,
    spec: &MotusSpec,
    tc: &TrainConfig,
    device: &Device,
    mut progress: impl FnMut(&LossPoint),
) -> Result<(Trainable, TrainReport), TrainError> {
    spec.validate(task).map_err(TrainError::Invalid)?;
    tc.validate()?;
    let started = Instant::now();
    let cfg = spec.motus_config();
    let demos = Demonstrations::record(task, &spec.clip_layout(), tc.episodes, tc.stats_episodes)?;
    let vlm = spec.latent_vlm(task, device).map_err(|e| TrainError::Invalid(e.to_string()))?;
    let mut model = Trainable::new(&cfg, device, tc.seed)?;
    if let Some(path) = &tc.init {
        model.varmap.load(path)?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(tc.seed ^ 0x3075_0001);
    let mut curve = Vec::new();
    let sigma = |rng: &mut ChaCha8Rng| tc.sigma(rng.random_range(0..tc.train_timesteps));
    let end = training::optimize(
        &model.varmap,
        &[POS_EMBEDDING],
        &tc.optimization(),
        started,
        |_| Ok::<_, TrainError>(StepDraw::new(&mut rng, &demos, tc.batch, sigma, device)?),
        |draw| {
            let features = batch_features(&vlm, &draw.batch)?;
            let Losses { video, action } = model.losses(draw, &features)?;
            let loss = ((&video * tc.video_weight)? + (&action * tc.action_weight)?)?;
            Ok::<_, TrainError>(StepLosses { loss, logged: [video, action] })
        },
        |p| {
            let point = LossPoint::new(&p, [tc.video_weight, tc.action_weight]);
            progress(&point);
            curve.push(point);
        },
    )?;
    let run = RunReport::new(&model.varmap, &demos, curve, end, started, device);
    let report = TrainReport { task: task.clone(), motus: spec.clone(), train: tc.clone(), run };
    Ok((model, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sigma_table_is_the_shifted_linspace() {
        let tc = TrainConfig::shipped();
        assert_eq!(tc.sigma(0), 1.0);
        // u = 0.5: 5·0.5 / (1 + 4·0.5) = 5/6
        assert!((tc.sigma(500) - 5.0 / 6.0).abs() < 1e-15);
        // the last entry u = 0.001, never σ = 0
        assert!((tc.sigma(999) - 0.005 / 1.004).abs() < 1e-15);
    }

    #[test]
    fn the_positional_table_is_sin_then_cos() {
        let t = pos_table(3, 4, &Device::Cpu).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        // ω = (1, 10000^(−1/2)); row 2: [sin 2, sin 0.02, cos 2, cos 0.02]
        let want = [2f64.sin(), 0.02f64.sin(), 2f64.cos(), 0.02f64.cos()];
        for (g, w) in t[2].iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-6, "{:?}", t[2]);
        }
        assert_eq!(t[0], [0.0, 0.0, 1.0, 1.0]);
    }
}
