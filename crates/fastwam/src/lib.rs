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
//! Precision: see [`linear`] — matmuls in the load dtype (f32 reference, bf16 speed path),
//! residual stream, norms, modulation, RoPE tables and solver latents in f32.

pub mod action;
mod block;
pub mod cache;
pub mod config;
mod embedding;
pub mod idm;
pub mod linear;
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
