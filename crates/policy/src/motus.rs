//! Motus on RoboTwin 2.0: raw cameras + joint state → model inputs → actions (spec `motus.md`
//! §3, §4.4, §7).
//!
//! **Image** (cameras `head`, `left_wrist`, `right_wrist`): the two wrist frames resized to
//! 160×120 (W×H) and placed side by side under the head frame (whose width must be 2 × 160),
//! then an aspect-preserving resize with black padding to H×W = 384×320 ([`Image::letterbox`]:
//! the spec does not say where the padding goes — the image is centered, the odd row / column
//! after it), values in [0, 1]. The VAE sees it as `2x − 1` (a 1-frame video → `c0`); the VLM as
//! the 8-bit image `RgbImage::from_unit_float` makes of it (the deploy code's PIL conversion).
//!
//! **State**: the 14 raw joint positions — Motus was trained on raw qpos, no normalization
//! (§7 step 1); checked for length and finiteness. Actions come out as absolute joint targets,
//! not de-normalized (§7 step 7). An optional statistics file supplies the per-dimension action
//! range that the OR state component divides by (`action`/`actions` min/max; profile §5).
//!
//! **Text / VLM**: prompt = the fixed scene prefix + the instruction; umT5 once per instruction
//! (zero-padded to `text_len`, then `text_embedding` and every group's cross-attention K/V once
//! per episode inside [`Motus::text_context`]); Qwen3-VL once per replan on (prompt, image).
//!
//! **ψ (OR prediction)**: the **last** decoded future frame of the final video latent (profile
//! `predicted_frame = "last"`), mapped back to [0, 1], and the final action of the chunk as the
//! predicted state (absolute joint targets).

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use wamachine_motus::stateful::MotusPolicy;
use wamachine_motus::Motus;
use wamachine_qwen3vl::{text_then_image_turn, Processor, Qwen3VL, RgbImage};
use wamachine_stateful::{BranchSample, FieldSpec, ModelError, ModelResult, Observation, ScoreInput, WamModel};
use wamachine_text::{TextTokenizer, Umt5Encoder};
use wamachine_vae::WanVae;

use crate::error::{PolicyError, Result};
use crate::image::Image;
use crate::observation::RawObservation;
use crate::pixels::Pipeline;
use crate::policy::{Kit, TextStage};
use crate::stats::{check_state, DatasetStats};

/// Camera names of a raw Motus observation.
pub const CAMERAS: [&str; 3] = ["head", "left_wrist", "right_wrist"];

/// The scene prefix of the RoboTwin deployment prompt (spec §3).
pub const SCENE_PREFIX: &str =
    "The whole scene is in a realistic, industrial art style with three views: a fixed rear \
camera, a movable left arm camera, and a movable right arm camera. The aloha robot is currently performing the \
following task: ";

/// Image preprocessing of Motus.
#[derive(Clone, Debug, PartialEq)]
pub struct Preprocess {
    /// Head camera size (H, W).
    pub head: (usize, usize),
    /// Wrist camera size as rendered (H, W).
    pub wrist_raw: (usize, usize),
    /// Wrist size in the composite (H, W) (120 × 160).
    pub wrist: (usize, usize),
    /// Model image (H, W) (384 × 320).
    pub size: (usize, usize),
}

impl Preprocess {
    /// RoboTwin 2.0: 240×320 head and wrist renders, wrists at 120×160, 384×320 model image.
    pub fn robotwin() -> Self {
        Self { head: (240, 320), wrist_raw: (240, 320), wrist: (120, 160), size: (384, 320) }
    }

    /// The composite `[H, W, 3]` in [0, 1].
    pub fn image(&self, head: &Image, left: &Image, right: &Image) -> Result<Image> {
        let (wh, ww) = self.wrist;
        if head.width() != 2 * ww {
            return Err(PolicyError::image(
                "head",
                format!("{} wide; the two {ww}-wide wrist images below it need {}", head.width(), 2 * ww),
            ));
        }
        let row = Image::hconcat(&[&left.resize(wh, ww)?, &right.resize(wh, ww)?])?;
        let composite = Image::vconcat(&[head, &row])?;
        Ok(composite.letterbox(self.size.0, self.size.1, 0.0)?.map(|x| x / 255.0))
    }
}

/// Everything Motus needs beyond the DiT.
pub struct MotusKit {
    pub model: Motus,
    pub vae: Arc<WanVae>,
    pub vlm: Arc<Qwen3VL>,
    pub processor: Arc<Processor>,
    pub text: TextStage<Umt5Encoder>,
    pub preprocess: Preprocess,
    /// `(F, H, W)` of the video latent (RoboTwin: 3 × 24 × 20).
    pub latent: (usize, usize, usize),
    /// Per-dimension action range for the OR state component.
    pub action_range: Option<Vec<f64>>,
    pub forecast: bool,
    pub device: Device,
}

impl MotusKit {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: Motus,
        vae: WanVae,
        vlm: Qwen3VL,
        processor: Processor,
        tokenizer: TextTokenizer,
        encoder: Umt5Encoder,
        preprocess: Preprocess,
        latent_frames: usize,
        stats: Option<&DatasetStats>,
        device: &Device,
    ) -> Result<Self> {
        let cfg = model.config().clone();
        let s = vae.config().spatial_stride();
        let (h, w) = preprocess.size;
        if !h.is_multiple_of(s) || !w.is_multiple_of(s) {
            return Err(PolicyError::Usage(format!("motus: a {h}×{w} image is not a multiple of the VAE stride {s}")));
        }
        let action_range =
            stats.map(|st| st.range(&["action", "actions"], cfg.action.action_dim).map(|r| r.span())).transpose()?;
        Ok(Self {
            model,
            vae: Arc::new(vae),
            vlm: Arc::new(vlm),
            processor: Arc::new(processor),
            text: TextStage::new(tokenizer, encoder),
            preprocess,
            latent: (latent_frames, h / s, w / s),
            action_range,
            forecast: true,
            device: device.clone(),
        })
    }
}

impl Kit for MotusKit {
    type Pipeline = MotusPipeline;

    fn id(&self) -> &'static str {
        "motus"
    }

    fn prompt(&self, instruction: &str) -> String {
        format!("{SCENE_PREFIX}{instruction}")
    }

    fn embed(&mut self, prompt: &str) -> Result<Tensor> {
        self.text.embed(prompt)
    }

    fn text_encodes(&self) -> usize {
        self.text.encodes()
    }

    fn pipeline(&self, text: &Tensor, prompt: &str, predictions: bool) -> Result<MotusPipeline> {
        let text = Arc::new(self.model.text_context(text)?);
        let (h, w) = self.preprocess.size;
        let ip = self.processor.image_processor();
        let image_tokens = (h / ip.patch_size) * (w / ip.patch_size) / (ip.merge_size * ip.merge_size);
        let vlm_tokens = self.processor.encode(&text_then_image_turn(prompt, image_tokens))?.len();
        let mut inner = MotusPolicy::new(self.model.clone(), text, self.latent, vlm_tokens, [3, h, w]);
        if let Some(range) = &self.action_range {
            let r: Vec<f32> = range.iter().map(|v| *v as f32).collect();
            inner = inner.with_action_range(Tensor::from_vec(r, range.len(), &self.device)?);
        }
        Ok(MotusPipeline {
            inner,
            vae: self.vae.clone(),
            vlm: self.vlm.clone(),
            processor: self.processor.clone(),
            prompt: prompt.to_string(),
            size: (h, w),
            forecast: self.forecast && predictions,
        })
    }

    fn preprocess(&self, raw: &RawObservation, index: u64) -> Result<Observation> {
        let p = &self.preprocess;
        let head = raw.camera("head", &CAMERAS, p.head)?;
        let left = raw.camera("left_wrist", &CAMERAS, p.wrist_raw)?;
        let right = raw.camera("right_wrist", &CAMERAS, p.wrist_raw)?;
        let image = p.image(head, left, right)?;
        let dims = self.model.config().action.state_dim;
        check_state(&raw.state, dims)?;
        let state: Vec<f32> = raw.state.iter().map(|v| *v as f32).collect();
        Ok(Observation::new(index)
            .with("image", image.to_chw(&self.device)?)
            .with("state", Tensor::from_vec(state, dims, &self.device)?))
    }
}

/// The Motus [`Pipeline`].
pub struct MotusPipeline {
    inner: MotusPolicy,
    vae: Arc<WanVae>,
    vlm: Arc<Qwen3VL>,
    processor: Arc<Processor>,
    prompt: String,
    size: (usize, usize),
    forecast: bool,
}

impl MotusPipeline {
    /// The VLM's last hidden state for (prompt, image `[3, H, W]` in [0, 1]).
    pub fn vlm_features(&self, image: &Tensor) -> ModelResult<Tensor> {
        let (h, w) = self.size;
        let hwc = image.permute((1, 2, 0))?.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let rgb = RgbImage::from_unit_float(h, w, &hwc).map_err(crate::error::model_err)?;
        let inputs =
            self.processor.motus_prompt(&self.prompt, &rgb, image.device()).map_err(crate::error::model_err)?;
        Ok(self.vlm.forward(&inputs)?)
    }
}

impl Pipeline for MotusPipeline {
    type Inner = MotusPolicy;
    type Extra = ();

    fn inner(&self) -> &MotusPolicy {
        &self.inner
    }

    fn observation_fields(&self) -> Vec<FieldSpec> {
        let (h, w) = self.size;
        vec![
            FieldSpec::new("image", [3, h, w]),
            FieldSpec::new("state", [self.inner.model().config().action.state_dim]),
        ]
    }

    fn encode(&self, observation: &Observation) -> ModelResult<(Observation, ())> {
        let image = observation.get("image")?;
        let latent = self.vae.encode(&image.affine(2.0, -1.0)?.unsqueeze(1)?.unsqueeze(0)?)?;
        let spec = &self.inner.spec().branches[0].tracks[0].shape;
        let (_, _, _, h, w) = latent.dims5()?;
        if (h, w) != (spec[3], spec[4]) {
            return Err(ModelError::msg(format!(
                "motus: the VAE gave a {h}×{w} latent, the DiT expects {}×{}",
                spec[3], spec[4]
            )));
        }
        let vlm = self.vlm_features(image)?;
        let inner = Observation::new(observation.index)
            .with("latent", latent)
            .with("state", observation.get("state")?.clone())
            .with("vlm", vlm);
        Ok((inner, ()))
    }

    fn forecast(&self, samples: &[BranchSample], _: &(), current: &Observation) -> ModelResult<Option<Observation>> {
        if !self.forecast {
            return Ok(None);
        }
        let sample = samples.first().ok_or("no sample")?;
        let video = self.vae.decode(&sample.tracks[0].to_dtype(DType::F32)?)?;
        let last = video.dim(2)? - 1;
        let image = ((video.narrow(2, last, 1)?.squeeze(2)?.squeeze(0)? + 1.0)? * 0.5)?;
        let actions = sample.tracks[1].to_dtype(DType::F32)?.squeeze(0)?;
        let state = actions.get(actions.dim(0)? - 1)?;
        Ok(Some(Observation::new(current.index + 1).with("image", image).with("state", state)))
    }

    /// Profile §5: image at model-input scale, state difference / action range (the adapter's).
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        self.inner.score_inputs(predicted, real)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrists_under_the_head_then_letterbox() {
        // head 1×2; wrists 2×2 each shrunk to 1×1 (their mean under the antialiased filter);
        // composite 2×2 into 4×2: scale 1, one black row above and below; values / 255
        let p = Preprocess { head: (1, 2), wrist_raw: (2, 2), wrist: (1, 1), size: (4, 2) };
        let head = Image::new(1, 2, 1, vec![255.0, 51.0]).unwrap();
        let left = Image::new(2, 2, 1, vec![0.0, 102.0, 102.0, 204.0]).unwrap();
        let right = Image::filled(2, 2, 1, 25.5);
        let out = p.image(&head, &left, &right).unwrap();
        let want = [0.0, 0.0, 1.0, 0.2, 0.4, 0.1, 0.0, 0.0];
        for (a, b) in out.data().iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{:?}", out.data());
        }
        let wide = Image::filled(1, 3, 1, 0.0);
        let e = p.image(&wide, &left, &right).unwrap_err().to_string();
        assert!(e.contains("camera `head`") && e.contains("3 wide"), "{e}");
    }

    #[test]
    fn full_size_image_fits_vae_and_vlm() {
        // 384 × 320 / 16 = 24 × 20 latents (spec §3); a fixed point of Qwen's smart resize
        let p = Preprocess::robotwin();
        let s = wamachine_vae::Config::wan22().spatial_stride();
        assert_eq!((p.size.0 / s, p.size.1 / s), (24, 20));
        let ip = wamachine_qwen3vl::ImageProcessor::qwen3_vl();
        assert_eq!(ip.smart_resize(p.size.0, p.size.1).unwrap(), p.size);
        assert_eq!((p.size.0 / 16) * (p.size.1 / 16) / 4, 120, "120 merged image tokens (spec §3)");
    }

    #[test]
    fn robotwin_composite_is_padded_not_scaled() {
        // 240×320 head + 120-high wrist row = 360×320 → 384×320: 12 black rows above and below
        let p = Preprocess::robotwin();
        let head = Image::filled(240, 320, 1, 255.0);
        let wrist = Image::filled(240, 320, 1, 255.0);
        let out = p.image(&head, &wrist, &wrist).unwrap();
        assert_eq!((out.height(), out.width()), (384, 320));
        assert_eq!((out.at(11, 0, 0), out.at(12, 0, 0), out.at(371, 5, 0), out.at(372, 5, 0)), (0.0, 1.0, 1.0, 0.0));
    }
}
