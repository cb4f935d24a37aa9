//! wamachine-core: checkpoint loading, the layer-split DiT contract and the DiT building blocks
//! shared by more than one model.
//!
//! - [`checkpoint`]: safetensors / torch-pickle loading, key mapping, strict VarBuilder backends.
//! - [`split`], [`hidden`], [`dit`]: the layer-split contract (`embed`, `blocks(h, a..b)`,
//!   `output`) and the per-stream hidden state Residual Rescaling works on.
//! - [`nn`]: the linear layer, norms, activations, AdaLN modulation, timestep sinusoid, RoPE,
//!   attention, patchify, and the Wan2.x DiT modules built from them ([`nn::wan`]).
//! - [`golden`]: comparison of computed tensors with the official-code golden vectors;
//!   [`json`]: typed config reads whose errors name the field.
//! - [`layout`]: memory order of strided views; [`device`]: `cpu` / `cuda[:N]` device selection; [`op_times`]: op-level GPU time breakdown;
//!   `cuda` (feature `cuda-runtime`): CUDA-event timer, GPU memory, CUDA-graph capture; `graphs`
//!   (feature `cuda-runtime`): a branch's layer segments replayed as CUDA graphs; [`segments`]: the
//!   same, or eager, in every build.
pub mod checkpoint;
#[cfg(feature = "cuda-runtime")]
pub mod cuda;
pub mod device;
pub mod dit;
pub mod golden;
#[cfg(feature = "cuda-runtime")]
pub mod graphs;
pub mod hidden;
pub mod json;
pub mod layout;
pub mod nn;
pub mod op_times;
pub mod segments;
pub mod split;

pub use dit::SplitDit;
pub use hidden::{Hidden, Stream};
pub use split::{LayerSplit, Segment};
