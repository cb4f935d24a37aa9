//! Strict loading of a Motus checkpoint (spec §8).
//!
//! The official file is DeepSpeed's `mp_rank_00_model_states.pt`: `{"module": Motus.state_dict()}`
//! with 5,431 entries for 1,989 tensors (helper modules repeat sub-models under alias prefixes,
//! `lm_head` is tied). [`KeyMap::motus`] selects `module` and collapses the aliases (verifying
//! shared storage). The canonical keys then split into two owners, each checked exactly:
//! - the denoiser, built strictly from `video_model.wan_model.*`, `action_expert.*`,
//!   `und_expert.*` (every missing, mis-shaped or unexpected key is an error);
//! - the VLM, `vlm_model.*`, owned by the Qwen3-VL component: skipped in the denoiser build by
//!   the named rule [`VLM_SKIP`], and accounted for key by key and shape by shape against
//!   [`VlmKeys::keys`].
//!
//! A denoiser-only file (a model whose und stream reads features from another source than the
//! bundled Qwen3-VL, e.g. the reacher models of `crates/sim`) loads with [`load_denoiser`]: every
//! key must be the denoiser's.

use std::path::Path;

use candle_core::{DType, Device};
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, Format, KeyMap};

use crate::config::Config;
use crate::model::Motus;
use crate::vlm::VlmKeys;

/// The key pattern of the VLM's weights and why the denoiser build skips them.
pub const VLM_SKIP: (&str, &str) =
    ("vlm_model.*", "Qwen3-VL weights, owned by the VLM component (checked against VlmConfig::keys)");

/// The key map of a checkpoint file: the DeepSpeed torch file is mapped by [`KeyMap::motus`];
/// a safetensors file (the goldens' `weights.safetensors`) already holds the canonical names.
pub fn key_map(format: Format) -> KeyMap {
    match format {
        Format::TorchZip => KeyMap::motus(),
        Format::Safetensors => KeyMap::new(),
    }
}

/// Loads the denoiser from `path` strictly, in `dtype` (f32 reference / bf16 speed path) on
/// `device`, after checking that the file's VLM part is exactly the one `cfg.vlm` describes.
/// All problems of both parts are reported together.
pub fn load(cfg: &Config, path: impl AsRef<Path>, dtype: DType, device: &Device) -> Result<Motus, CheckpointError> {
    let path = path.as_ref();
    let raw = Checkpoint::open(path)?;
    let keymap = key_map(raw.format());
    let vlm = cfg.vlm.check_checkpoint(&raw.map(&keymap)?);
    let dit = Checkpoint::open(path)?.map(&keymap.skip(VLM_SKIP.0, VLM_SKIP.1))?;
    let model = build_strict(&dit, dtype, device, |vb| Motus::new(cfg, vb));
    match (vlm, model) {
        (Ok(()), model) => model,
        (Err(vlm), Ok(_)) => Err(vlm),
        (
            Err(CheckpointError::Mismatch { file, mut problems }),
            Err(CheckpointError::Mismatch { problems: more, .. }),
        ) => {
            problems.extend(more);
            Err(CheckpointError::Mismatch { file, problems })
        }
        (Err(vlm), Err(_)) => Err(vlm),
    }
}

/// Loads the denoiser from a file without the VLM part, strictly: every missing, mis-shaped
/// or unexpected key is an error (a `vlm_model.*` key included).
pub fn load_denoiser(
    cfg: &Config,
    path: impl AsRef<Path>,
    dtype: DType,
    device: &Device,
) -> Result<Motus, CheckpointError> {
    let raw = Checkpoint::open(path.as_ref())?;
    let keymap = key_map(raw.format());
    build_strict(&raw.map(&keymap)?, dtype, device, |vb| Motus::new(cfg, vb))
}
