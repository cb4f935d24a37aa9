//! Strict loading of Qwen3-VL weights (HF names `model.visual.*`, `model.language_model.*`).

use std::path::Path;

use candle_core::{DType, Device};
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, KeyMap};

use crate::config::Config;
use crate::model::Qwen3VL;

/// The one key the encoder never reads, and why it is skipped.
pub const LM_HEAD_SKIP: (&str, &str) = (
    "lm_head.weight",
    "LM head: unused by the encoder, which returns hidden states (tied to embed_tokens when present)",
);

/// The key map of an HF-layout file: names as stored, `lm_head.weight` skipped by name.
pub fn key_map() -> KeyMap {
    KeyMap::new().skip(LM_HEAD_SKIP.0, LM_HEAD_SKIP.1)
}

/// Builds the model strictly from an already mapped checkpoint whose keys are the HF names
/// (e.g. the `vlm_model.` part of a Motus checkpoint after `select("vlm_model")`): every missing,
/// mis-shaped and unexpected key is reported together.
pub fn load_from(ckpt: &Checkpoint, cfg: &Config, dtype: DType, device: &Device) -> Result<Qwen3VL, CheckpointError> {
    build_strict(ckpt, dtype, device, |vb| Qwen3VL::new(cfg, vb))
}

/// Loads an HF-layout file (safetensors or torch pickle) strictly, in `dtype` (f32 reference /
/// bf16 speed path) on `device`.
pub fn load(cfg: &Config, path: impl AsRef<Path>, dtype: DType, device: &Device) -> Result<Qwen3VL, CheckpointError> {
    let ckpt = Checkpoint::open(path.as_ref())?.map(&key_map())?;
    load_from(&ckpt, cfg, dtype, device)
}
