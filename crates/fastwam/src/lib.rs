//! Fast-WAM-IDM (docs/specs/fast-wam-idm.md): a Wan2.2 video DiT and an action DiT coupled by
//! Mixture-of-Transformers attention, run in the IDM order — 10 video-only denoising steps, one
//! t = 0 video prefill that caches every layer's K/V, 10 action steps reading that cache.
//!
//! - [`Config`] (`Config::libero()`, `Config::from_golden_json`, the `[model]` table of
//!   `models/fastwam.toml`) and [`FastWam`] (strict loading of the released checkpoint layout).
//! - Two layer-split branches ([`wamachine_core::SplitDit`]): [`VideoDit`] with its
//!   [`VideoCondition`] (context K/V per layer, RoPE, mask, t = 0 time rows) and [`ActionDit`]
//!   with its [`ActionCondition`], which holds the video [`PrefillCache`].
//! - [`idm`]: solver glue (per-branch flow Euler, the frame-0 reset hook, [`idm::replan`]);
//!   [`postprocess`]: dataset (de)normalisation and gripper handling.
//! - [`verify()`]: the golden check behind `wamachine verify --model fastwam`.
//!
//! Precision: the weights of the matmuls (every linear, the patch embedding) are held in the
//! compute dtype chosen at load time (f32 reference, bf16 speed path) and each linear casts its
//! input to it; the residual stream, norms, modulation and time tables, RoPE tables, the model
//! outputs and the solver latents stay in f32 ([`STREAM_DTYPE`]).

pub mod action;
pub mod cache;
pub mod config;
pub mod idm;
pub mod mask;
pub mod model;
pub mod postprocess;
pub mod rope;
pub mod verify;
pub mod video;

pub use action::{ActionCondition, ActionDit, ActionStep};
pub use cache::PrefillCache;
pub use config::{ActionConfig, Config, ConfigError, SamplerConfig, Sizes, VideoConfig};
pub use model::{FastWam, StepInput};
pub use verify::verify;
pub use video::{VideoCondition, VideoDit, VideoStep};

/// Dtype of the residual stream, the modulation and time tables and the model outputs.
pub const STREAM_DTYPE: candle_core::DType = candle_core::DType::F32;
