//! [`Qwen3VL`]: HF `Qwen3VLModel` (vision tower + language model) returning the final-norm
//! hidden states of every prompt position (what Motus feeds its `vlm_adapter`).

use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::Config;
use crate::position::{Grid, InputError, RopeIndex};
use crate::tap::{Probe, Tap};
use crate::text::{DeepStack, TextModel};
use crate::vision::VisionModel;

/// The processor output for a batch of prompts (HF's `input_ids`, `attention_mask`,
/// `pixel_values`, `image_grid_thw`).
#[derive(Clone, Debug)]
pub struct Inputs {
    /// `[B, L]` token ids (any integer dtype), image-pad tokens at the image positions.
    pub input_ids: Tensor,
    /// `[B, L]` 1 = token, 0 = padding; `None` = all tokens.
    pub attention_mask: Option<Tensor>,
    /// `[n_patches, C·T·P·P]` patches of all images in prompt order; `None` for text only.
    pub pixel_values: Option<Tensor>,
    /// Patch grid of each image, in prompt order.
    pub image_grid_thw: Vec<Grid>,
}

/// The token ids and mask of [`Inputs`] on the host (they drive positions and scatter).
struct HostTokens {
    ids: Vec<Vec<u32>>,
    mask: Option<Vec<Vec<bool>>>,
}

impl HostTokens {
    fn new(inputs: &Inputs) -> Result<Self> {
        let ids = inputs.input_ids.to_dtype(DType::I64)?.to_vec2::<i64>()?;
        let ids = ids
            .into_iter()
            .map(|row| {
                row.into_iter()
                    .map(|t| u32::try_from(t).map_err(|_| bad("input_ids", format!("token id {t}"))))
                    .collect()
            })
            .collect::<Result<Vec<Vec<u32>>>>()?;
        let mask = match &inputs.attention_mask {
            None => None,
            Some(m) => {
                if m.dims() != inputs.input_ids.dims() {
                    return Err(bad(
                        "attention_mask",
                        format!("{:?} for input_ids {:?}", m.dims(), inputs.input_ids.dims()),
                    ));
                }
                let m = m.to_dtype(DType::I64)?.to_vec2::<i64>()?;
                let m: Vec<Vec<bool>> = m.into_iter().map(|r| r.into_iter().map(|v| v != 0).collect()).collect();
                // an all-ones mask is no mask
                (!m.iter().flatten().all(|&v| v)).then_some(m)
            }
        };
        Ok(Self { ids, mask })
    }

    /// Flat indices `b·L + l` of the image-pad tokens, in prompt order.
    fn visual_rows(&self, image_token: u32) -> Vec<u32> {
        let len = self.ids.first().map_or(0, Vec::len);
        let flat =
            self.ids.iter().enumerate().flat_map(|(b, r)| r.iter().enumerate().map(move |(l, &t)| (b * len + l, t)));
        flat.filter(|&(_, t)| t == image_token).map(|(i, _)| i as u32).collect()
    }
}

fn bad(what: &'static str, detail: String) -> candle_core::Error {
    InputError::Shape { what, detail }.into()
}

/// Qwen3-VL (HF `Qwen3VLForConditionalGeneration.model`), key tree `model.visual.*` and
/// `model.language_model.*`.
#[derive(Clone, Debug)]
pub struct Qwen3VL {
    cfg: Config,
    visual: VisionModel,
    language_model: TextModel,
}

impl Qwen3VL {
    /// Builds the model from a `VarBuilder` at the checkpoint root (HF names; the tied
    /// `lm_head` is not requested).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("model");
        Ok(Self {
            cfg: cfg.clone(),
            visual: VisionModel::new(&cfg.vision, vb.pp("visual"))?,
            language_model: TextModel::new(&cfg.text, vb.pp("language_model"))?,
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    pub fn visual(&self) -> &VisionModel {
        &self.visual
    }

    pub fn language_model(&self) -> &TextModel {
        &self.language_model
    }

    /// The 3-D position ids and rope deltas of `inputs` (HF `get_rope_index`).
    pub fn rope_index(&self, inputs: &Inputs) -> Result<RopeIndex> {
        let host = HostTokens::new(inputs)?;
        Ok(RopeIndex::new(&self.cfg, &host.ids, host.mask.as_deref(), &inputs.image_grid_thw)?)
    }

    /// `[B, L]` (u8) 1 at the image-token positions (HF `visual_pos_masks`).
    pub fn visual_pos_mask(&self, inputs: &Inputs) -> Result<Tensor> {
        inputs.input_ids.to_dtype(DType::I64)?.eq(self.cfg.image_token_id as i64)
    }

    /// `hidden_states[-1]` of the language model: the final-norm hidden states `[B, L, hidden]`
    /// of every position (spec motus §2.4).
    pub fn forward(&self, inputs: &Inputs) -> Result<Tensor> {
        self.forward_tapped(inputs, &mut ())
    }

    /// [`Self::forward`], showing every intermediate to `tap`.
    pub fn forward_tapped(&self, inputs: &Inputs, tap: &mut impl Tap) -> Result<Tensor> {
        let host = HostTokens::new(inputs)?;
        let index = RopeIndex::new(&self.cfg, &host.ids, host.mask.as_deref(), &inputs.image_grid_thw)?;
        let (b, l) = (index.batch(), index.len());
        let device = self.language_model.device();
        let ids = Tensor::from_vec(host.ids.concat(), (b, l), device)?;
        let mut embeds = self.language_model.embed(&ids)?;
        let vision = match (&inputs.pixel_values, inputs.image_grid_thw.is_empty()) {
            (Some(pixels), false) => {
                Some(self.visual.forward_tapped(&pixels.to_device(device)?, &inputs.image_grid_thw, tap)?)
            }
            (None, true) => None,
            _ => return Err(bad("pixel_values", "pixel_values and image_grid_thw must be given together".into())),
        };
        let visual = if vision.is_some() { host.visual_rows(self.cfg.image_token_id) } else { Vec::new() };
        let n_visual = visual.len();
        if let Some(v) = &vision {
            // inputs_embeds.masked_scatter(image_mask, image_embeds)
            let n = v.image_embeds.dim(0)?;
            if visual.len() != n {
                return Err(bad("input_ids", format!("{} image tokens for {n} image features", visual.len())));
            }
            let hidden = embeds.dim(2)?;
            let flat = Tensor::cat(&[embeds.reshape((b * l, hidden))?, v.image_embeds.to_dtype(embeds.dtype())?], 0)?;
            let mut index: Vec<u32> = (0..(b * l) as u32).collect();
            for (k, &r) in visual.iter().enumerate() {
                index[r as usize] = (b * l + k) as u32;
            }
            embeds = flat.index_select(&Tensor::from_vec(index, b * l, device)?, 0)?.reshape((b, l, hidden))?;
        }
        let rows = Tensor::from_vec(visual, n_visual, device)?;
        tap.record(Probe::InputsEmbeds, &embeds)?;
        let deepstack = vision.as_ref().map(|v| DeepStack { rows: &rows, features: &v.deepstack });
        self.language_model.forward(&embeds, &index, host.mask.as_deref(), deepstack, tap)
    }
}
