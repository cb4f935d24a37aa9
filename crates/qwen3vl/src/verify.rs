//! [`verify`]: every golden row of `tests/golden/qwen3vl` recomputed and checked
//! (CONVENTIONS.md tolerances; the whole encoder is one call, so every row is single-call).
//!
//! - `pixel_values`, `image_grid_thw`: the image processor on `image` (the golden run used the
//!   slow `Qwen2VLImageProcessor` with `do_resize=False`);
//! - `text.position_ids`, `text.rope_deltas`, `text.visual_pos_mask`: `get_rope_index`;
//! - everything else: one forward on the recorded `input_ids` / `pixel_values`, every
//!   intermediate taken from that one run ([`check_forward`], also used for Motus's `vlm.*`).
//!
//! Inputs: `input_ids`, `attention_mask`, `image`.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result, Tensor, D};
use wamachine_core::golden::{Golden, Kind, Report, VerifyError};

use crate::config::Config;
use crate::load::load;
use crate::model::{Inputs, Qwen3VL};
use crate::position::Grid;
use crate::processor::{ImageProcessor, Normalize, RgbImage};
use crate::tap::{Probe, Tap};

/// Golden row names of one recorded forward; rows a golden folder does not hold are skipped.
pub struct RowNames {
    pub position_ids: &'static str,
    pub rope_deltas: &'static str,
    pub visual_pos_mask: &'static str,
    pub last_hidden: &'static str,
    /// Name of an intermediate's row.
    pub probe: fn(Probe) -> String,
}

/// The names of `tests/golden/qwen3vl`.
pub const QWEN3VL_ROWS: RowNames = RowNames {
    position_ids: "text.position_ids",
    rope_deltas: "text.rope_deltas",
    visual_pos_mask: "text.visual_pos_mask",
    last_hidden: "last_hidden_state",
    probe: |p| match p {
        Probe::PatchEmbed => "vision.patch_embed".into(),
        Probe::PosEmbeds => "vision.pos_embeds".into(),
        Probe::RotPosEmb => "vision.rot_pos_emb".into(),
        Probe::VisionBlock(i) => format!("vision.block.{i}.output"),
        Probe::ImageEmbeds => "vision.image_embeds".into(),
        Probe::Deepstack(j) => format!("vision.deepstack.{j}"),
        Probe::InputsEmbeds => "text.inputs_embeds".into(),
        Probe::RopeCos => "text.rope_cos".into(),
        Probe::RopeSin => "text.rope_sin".into(),
        Probe::TextLayer(i) => format!("text.layer.{i}.output"),
        Probe::AfterDeepstack(i) => format!("text.layer.{i}.after_deepstack"),
    },
};

/// Builds the golden model from `config.json` and `weights.safetensors` (strictly, f32, CPU),
/// runs every recorded computation and checks every golden tensor.
pub fn verify(golden: &Golden, report: &mut Report) -> std::result::Result<(), VerifyError> {
    verify_on(golden, report, DType::F32, &Device::Cpu)
}

/// [`verify`] with the model in `dtype` on `device` (e.g. the bf16 speed path on a GPU); the
/// image processor and the position ids stay on the host. Only f32 is expected to meet the
/// CONVENTIONS.md tolerances.
pub fn verify_on(
    golden: &Golden,
    report: &mut Report,
    dtype: DType,
    device: &Device,
) -> std::result::Result<(), VerifyError> {
    let cfg = Config::from_golden_json(golden.config()).map_err(|e| VerifyError::Config(e.to_string()))?;
    let model = load(&cfg, golden.dir().join("weights.safetensors"), dtype, device)?;
    let get = |name: &str| golden.tensor(name).cloned();

    // the slow processor with resizing off, as the golden run
    let processor =
        ImageProcessor { do_resize: false, normalize: Normalize::Separate, ..ImageProcessor::for_config(&cfg) };
    let image = RgbImage::from_tensor(&get("image")?).map_err(|e| VerifyError::Config(e.to_string()))?;
    let (pixel_values, grid) =
        processor.preprocess(&image, &Device::Cpu).map_err(|e| VerifyError::Config(e.to_string()))?;
    report.check(golden, "pixel_values", &pixel_values, Kind::SingleCall)?;
    let thw = Tensor::new(&[[grid.t as i64, grid.h as i64, grid.w as i64]], &Device::Cpu)?;
    report.check(golden, "image_grid_thw", &thw, Kind::SingleCall)?;

    let inputs = Inputs {
        input_ids: get("input_ids")?,
        attention_mask: Some(get("attention_mask")?),
        pixel_values: Some(get("pixel_values")?),
        image_grid_thw: Grid::from_tensor(&get("image_grid_thw")?)?,
    };
    check_forward(golden, report, &model, &inputs, &QWEN3VL_ROWS)?;
    for name in ["input_ids", "attention_mask", "image"] {
        report.input(golden, name)?;
    }
    Ok(())
}

/// Runs `model` on `inputs` once and checks the position ids, rope deltas, visual mask, every
/// recorded intermediate and the last hidden state under `names`.
pub fn check_forward(
    golden: &Golden,
    report: &mut Report,
    model: &Qwen3VL,
    inputs: &Inputs,
    names: &RowNames,
) -> std::result::Result<(), VerifyError> {
    let cpu = &Device::Cpu;
    let index = model.rope_index(inputs)?;
    let mut rows = vec![
        (names.position_ids.to_string(), index.position_ids(cpu)?),
        (names.rope_deltas.to_string(), index.rope_deltas(cpu)?),
        (names.visual_pos_mask.to_string(), model.visual_pos_mask(inputs)?.to_dtype(DType::I64)?),
    ];
    let mut tap = Collect { names: names.probe, rows: BTreeMap::new() };
    let last = model.forward_tapped(inputs, &mut tap)?;
    rows.extend(tap.rows);
    rows.push((names.last_hidden.to_string(), last));
    for (name, tensor) in rows {
        if golden.tensor(&name).is_ok() {
            report.check(golden, &name, &tensor, Kind::SingleCall)?;
        }
    }
    Ok(())
}

/// Keeps every probe under its row name (cos/sin as HF's `cat(c, c)`).
struct Collect {
    names: fn(Probe) -> String,
    rows: BTreeMap<String, Tensor>,
}

impl Tap for Collect {
    fn record(&mut self, probe: Probe, tensor: &Tensor) -> Result<()> {
        let tensor = match probe {
            Probe::RopeCos | Probe::RopeSin => Tensor::cat(&[tensor, tensor], D::Minus1)?,
            _ => tensor.clone(),
        };
        self.rows.insert((self.names)(probe), tensor);
        Ok(())
    }
}
