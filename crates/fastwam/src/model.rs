//! The whole Fast-WAM-IDM parameter set (spec §7): `mot.mixtures.video`, `mot.mixtures.action`
//! and `proprio_encoder`, loaded strictly from the released checkpoint layout.

use std::path::Path;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, KeyMap};
use wamachine_core::nn::{Linear, RopeTable};

use crate::action::{ActionCondition, ActionDit};
use crate::cache::PrefillCache;
use crate::config::Config;
use crate::video::{VideoCondition, VideoDit};

/// The per-step input of either branch: the latent entering the step and its timestep t
/// (0..1000 scale, `t = 1000·σ`).
#[derive(Clone, Debug)]
pub struct StepInput {
    pub latent: Tensor,
    pub t: f64,
}

/// Fast-WAM-IDM: both experts (one [`SplitDit`](wamachine_core::SplitDit) each) and the
/// proprio encoder.
#[derive(Clone, Debug)]
pub struct FastWam {
    video: VideoDit,
    action: ActionDit,
    proprio_encoder: Linear,
    /// The action chunk's RoPE table, built once (every replan's action condition holds it).
    action_rope: RopeTable,
    cfg: Config,
}

impl FastWam {
    /// Builds the model from `vb` rooted at the payload: `mot.mixtures.{video,action}.*`,
    /// `proprio_encoder.{weight,bias}`. `vb`'s dtype is the compute dtype (the crate docs' precision rule).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let mixtures = vb.pp("mot").pp("mixtures");
        let action = ActionDit::new(&cfg.action, mixtures.pp("action"))?;
        Ok(Self {
            video: VideoDit::new(&cfg.video, mixtures.pp("video"))?,
            action_rope: action.rope(cfg.sizes.action_horizon, vb.device())?,
            action,
            proprio_encoder: Linear::new(cfg.proprio_dim, cfg.video.text_dim, vb.pp("proprio_encoder"))?,
            cfg: cfg.clone(),
        })
    }

    /// Loads a checkpoint strictly: the released `torch.save` payload (`.pt`) or its flattened
    /// safetensors form. Every missing, mis-shaped and unexpected key is reported together.
    pub fn load(
        cfg: &Config,
        path: impl AsRef<Path>,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, CheckpointError> {
        let ckpt = Checkpoint::open(path)?.map(&KeyMap::fastwam())?;
        build_strict(&ckpt, dtype, device, |vb| Self::new(cfg, vb))
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The device of the weights.
    pub fn device(&self) -> &Device {
        self.action_rope.angles().device()
    }

    /// The video expert (the video branch of the layer-split contract).
    pub fn video(&self) -> &VideoDit {
        &self.video
    }

    /// The action expert (the action branch of the layer-split contract).
    pub fn action(&self) -> &ActionDit {
        &self.action
    }

    /// `ctx = [text ; proprio_encoder(proprio)]` (spec §6.1): `text [B, L_t, text_dim]`,
    /// `proprio [B, proprio_dim]` (normalised) → `[B, L_t + 1, text_dim]` (compute dtype).
    pub fn context(&self, text: &Tensor, proprio: &Tensor) -> Result<Tensor> {
        let p = self.proprio_encoder.forward(proprio)?.unsqueeze(1)?;
        Tensor::cat(&[&text.to_dtype(p.dtype())?, &p], 1)
    }

    /// The video branch's replan condition for `context` and latents `(T, H, W)`.
    pub fn video_condition(&self, context: &Tensor, latent: (usize, usize, usize)) -> Result<VideoCondition> {
        self.video.condition(context, latent)
    }

    /// The prefill of the final video latent (spec §4.4).
    pub fn prefill(&self, video: &Tensor, cond: &VideoCondition) -> Result<PrefillCache> {
        self.video.prefill(video, cond)
    }

    /// The action branch's replan condition, holding `prefill`.
    pub fn action_condition(&self, context: &Tensor, prefill: PrefillCache) -> Result<ActionCondition> {
        self.action.condition(context, prefill, &self.action_rope)
    }
}
