//! [`verify`]: recomputes every golden row of the `umt5` folder (Wan-format files) and records it.
//!
//! - `input_ids`, `attention_mask`: inputs.
//! - `embeddings`: the token lookup of `input_ids`.
//! - `relative_position_bucket` `[L, L]` and `layer.{i}.position_bias` `[1, heads, L, L]`: the
//!   shared buckets and each layer's own bias.
//! - `layer.{i}.attn_residual`, `layer.{i}.output`: layer i run once on the golden input of the
//!   layer (`embeddings` for layer 0, `layer.{i−1}.output` after), with the padding mask.
//! - `last_hidden_state`: the whole forward from `input_ids` and `attention_mask`.
//!
//! Every row is a single call (one encoder forward or one stage of it) and is compared whole,
//! padded positions included: the padded query rows attend to the real keys and are
//! deterministic (Wan and HF agree on them exactly; Wan then drops them, `u[:seq_len]`).

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::{Golden, Kind, Report, VerifyError};

use crate::config::Config;
use crate::umt5::{key_mask, LoadError, Umt5Encoder};

/// Builds the encoder from `golden.config()` (a HF `UMT5Config`) and the folder's Wan-format
/// checkpoint, runs every recorded computation in f32 on the CPU and checks each golden tensor.
/// Expects the golden opened on `wan_io.safetensors` (`Golden::open_with(dir, "wan_io.safetensors")`);
/// the HF `io.safetensors` has the same names and values.
pub fn verify(golden: &Golden, report: &mut Report) -> Result<(), VerifyError> {
    verify_on(golden, report, DType::F32, &Device::Cpu)
}

/// [`verify`] with the model in `dtype` on `device` (e.g. the bf16 speed path on a GPU; the
/// golden inputs fed between layers are cast to `dtype`). Only f32 is expected to meet the
/// CONVENTIONS.md tolerances.
pub fn verify_on(golden: &Golden, report: &mut Report, dtype: DType, device: &Device) -> Result<(), VerifyError> {
    let cfg = Config::from_golden_json(golden.config()).map_err(|e| VerifyError::Config(e.to_string()))?;
    let model = load_golden(golden.dir(), &cfg, dtype, device)?;
    let single = Kind::SingleCall;
    let fed = |name: &str| -> Result<Tensor, VerifyError> { Ok(golden.tensor(name)?.to_device(device)?) };
    let ids = fed("input_ids")?;
    let mask = fed("attention_mask")?;
    report.input(golden, "input_ids")?;
    report.input(golden, "attention_mask")?;

    report.check(golden, "embeddings", &model.embed(&ids)?, single)?;
    let (_, len) = ids.dims2()?;
    let buckets = model.buckets(len)?;
    report.check(golden, "relative_position_bucket", &buckets, single)?;
    let key_mask = key_mask(&mask)?;
    let mut input = fed("embeddings")?.to_dtype(dtype)?;
    for (i, block) in model.blocks().iter().enumerate() {
        report.check(golden, &format!("layer.{i}.position_bias"), &block.position_bias(&buckets)?, single)?;
        let (h, y) = block.forward_parts(&input, &buckets, Some(&key_mask))?;
        report.check(golden, &format!("layer.{i}.attn_residual"), &h, single)?;
        let output = format!("layer.{i}.output");
        report.check(golden, &output, &y, single)?;
        input = fed(&output)?.to_dtype(dtype)?;
    }
    report.check(golden, "last_hidden_state", &model.forward(&ids, Some(&mask))?, single)?;
    Ok(())
}

/// The encoder of a golden folder: Wan's `torch.save` state dict `wan_checkpoint.pth` when
/// present, else `wan_weights.safetensors` (same values), loaded strictly.
pub fn load_golden(dir: &Path, cfg: &Config, dtype: DType, device: &Device) -> Result<Umt5Encoder, VerifyError> {
    let official = dir.join("wan_checkpoint.pth");
    let path = if official.exists() { official } else { dir.join("wan_weights.safetensors") };
    Umt5Encoder::load(cfg, path, dtype, device).map_err(|e| match e {
        LoadError::Config(e) => VerifyError::Config(e.to_string()),
        LoadError::Checkpoint(e) => VerifyError::Checkpoint(e),
        LoadError::Dtype(d) => VerifyError::Model(candle_core::Error::UnsupportedDTypeForOp(d, "umT5 encoder")),
    })
}
