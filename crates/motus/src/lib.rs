//! wamachine-motus: the Motus denoising network (thu-ml, RoboTwin 2.0; `docs/specs/motus.md`).
//!
//! Three experts — video (Wan2.2-TI2V DiT), action and understanding (und) — run in
//! `num_layers` coupled layer groups that share one joint self-attention (spec §5). [`Motus`]
//! implements the layer-split contract over those groups: `embed` → `blocks(h, a..b)` →
//! `output`, with a [`Hidden`](wamachine_core::Hidden) carrying the video, action and und streams
//! so Residual Rescaling can split the stack anywhere.
//!
//! Per replan, once ([`Condition`]): `h_u^0` from the VLM's last hidden state
//! ([`VlmFeatures`], produced by a [`VisionLanguageEncoder`]), the text context with every
//! group's cross-attention K/V ([`TextContext`], per instruction), the state token, the
//! observation latent and the video RoPE table. Per call ([`StepContext`]): one row of time
//! embedding and projection per expert. [`MotusSolver`] drives the 10-step flow Euler with the
//! frame-0 reset.
//!
//! ```no_run
//! # fn demo(vlm: wamachine_motus::VlmFeatures, t5: candle_core::Tensor, state: candle_core::Tensor,
//! #         c0: candle_core::Tensor, noise_v: candle_core::Tensor, noise_a: candle_core::Tensor)
//! #         -> Result<(), Box<dyn std::error::Error>> {
//! use candle_core::{DType, Device};
//! use std::sync::Arc;
//! use wamachine_motus::{load, Config, MotusSolver};
//! use wamachine_solver::FlowConfig;
//!
//! let cfg = Config::robotwin2();
//! let model = load(&cfg, "Motus_robotwin2/mp_rank_00_model_states.pt", DType::BF16, &Device::new_cuda(0)?)?;
//! let text = Arc::new(model.text_context(&t5)?); // once per instruction
//! let cond = model.condition(&vlm, text, &state, &c0, 3)?; // once per replan
//! let solver = MotusSolver::new(FlowConfig::motus(), &cond)?;
//! let end = solver.run(&model, &cond, solver.start(&noise_v, &noise_a, 0)?, |_, _| {})?;
//! let (_video, actions) = solver.sample(&end)?; // [1, 16, 14] joint targets
//! # Ok(()) }
//! ```

pub mod action_expert;
pub mod condition;
pub mod config;
pub mod group;
pub mod load;
pub mod model;
mod nn;
pub mod sampler;
pub mod und_expert;
pub mod verify;
pub mod vlm;
pub mod wan_model;

pub use condition::{Condition, TextContext};
pub use config::{ActionConfig, Config, ConfigError, UndConfig, VideoConfig};
pub use group::{Probe, Tap};
pub use load::{key_map, load, load_denoiser, VLM_SKIP};
pub use model::{video_rope_axes, Motus, MotusInput, MotusOutput, StepContext};
pub use sampler::{Frame0Reset, JointState, MotusSolver};
pub use verify::verify;
pub use vlm::{VisionLanguageEncoder, VlmConfig, VlmFeatures, VlmKeys, VlmPrompt};
pub use wamachine_core::nn::wan::TimeCond;
