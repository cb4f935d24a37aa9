//! wamachine: a training-free stateful inference runtime for World Action Models.
//!
//! This facade re-exports the workspace crates:
//! - [`core`]: checkpoint loading, the layer-split DiT contract, shared DiT blocks, goldens;
//! - [`solver`]: the samplers (RES multistep, flow-matching Euler) with the state as a value;
//! - [`cosmos`], [`fastwam`], [`motus`]: the three architectures;
//! - [`stateful`]: Trajectory Remapping, Observation Rebinding, Residual Rescaling;
//! - [`policy`]: the road from raw observations to actions — one adapter and one builder per
//!   model, the closed-loop `Policy` API;
//! - [`sim`]: the moving-target reacher task and the model trained on it;
//! - [`vae`]: the Wan2.1 / Wan2.2 video VAEs;
//! - [`text`], [`qwen3vl`]: the text encoders (umT5, T5) and Motus's vision-language encoder.
pub use wamachine_core as core;
pub use wamachine_cosmos as cosmos;
pub use wamachine_fastwam as fastwam;
pub use wamachine_motus as motus;
pub use wamachine_policy as policy;
pub use wamachine_qwen3vl as qwen3vl;
pub use wamachine_sim as sim;
pub use wamachine_solver as solver;
pub use wamachine_stateful as stateful;
pub use wamachine_text as text;
pub use wamachine_vae as vae;

pub mod cli;
