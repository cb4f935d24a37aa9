//! Fast-WAM-IDM on LIBERO: raw cameras + proprio → model inputs → actions (spec
//! `fast-wam-idm.md` §6.1, §6.2, §6.4, §7.2).
//!
//! **Images** (cameras `primary` = `agentview_image`, `wrist` = `robot0_eye_in_hand_image`,
//! rendered 256×256): rotated 180°, center-crop-resized to 224×224 (antialiased bilinear; a
//! plain resize for square renders), concatenated side by side `[primary | wrist]` → 224×448,
//! scaled `x·2/255 − 1`; VAE-encoded as a 1-frame video → the first-frame latent.
//!
//! **State**: the 8-D proprio (EEF position 3, axis-angle 3, gripper qpos 2) normalized with the
//! dataset stats (`x·scale + offset`, dims with range < 1e-4 only shifted) and clamped to
//! [−5, 5]; actions de-normalized and the gripper rescaled, inverted and binarized
//! ([`wamachine_fastwam::postprocess`]). The stats file's keys are not named by the spec: a
//! `proprio` and an `action`/`actions` range in either layout of [`crate::stats`].
//!
//! **Text**: `"A video recorded from a robot's point of view executing the following
//! instruction: {task}"` → umT5 (128 tokens), once per instruction.
//!
//! **ψ (OR prediction)**: the final video latent VAE-decoded (1 + 4(F − 1) frames); decoded
//! frame i is control step `4·i` after the observation, the next observation comes after
//! `replan_steps` executed actions (10 of 32): the frame nearest `replan_steps / 4` (step 10
//! lies halfway between frames 2 and 3 — ties go to the **later** frame, the first one at or
//! after the next observation; CONVENTIONS "OR predicted frame"), split back into the primary
//! and wrist halves. Fast-WAM predicts no proprio: the predicted state is the current one (the
//! profile scores the two images only, in [−1, 1]).

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use wamachine_fastwam::postprocess::MinMax;
use wamachine_fastwam::stateful::FastWamPolicy;
use wamachine_fastwam::FastWam;
use wamachine_stateful::{BranchSample, FieldSpec, ModelError, ModelResult, Observation, ScoreInput};
use wamachine_text::{TextTokenizer, Umt5Encoder};
use wamachine_vae::WanVae;

use crate::error::{PolicyError, Result};
use crate::image::Image;
use crate::observation::RawObservation;
use crate::pixels::Pipeline;
use crate::policy::{Kit, TextStage};
use crate::stats::{check_state, DatasetStats};

/// Camera names of a raw Fast-WAM observation.
pub const CAMERAS: [&str; 2] = ["primary", "wrist"];

/// The prompt template of the LIBERO eval (spec §6.1).
pub const PROMPT: &str = "A video recorded from a robot's point of view executing the following instruction: ";

/// Image preprocessing of Fast-WAM.
#[derive(Clone, Debug, PartialEq)]
pub struct Preprocess {
    /// Rendered camera size (H, W).
    pub raw: (usize, usize),
    /// Per-camera model size (H, W) (224 × 224).
    pub size: (usize, usize),
}

impl Preprocess {
    pub fn libero() -> Self {
        Self { raw: (256, 256), size: (224, 224) }
    }

    /// One camera: rotate 180°, center-crop-resize, scale to [−1, 1].
    pub fn image(&self, image: &Image) -> Result<Image> {
        Ok(image.rotate_180().center_crop_resize(self.size.0, self.size.1)?.map(|x| x * 2.0 / 255.0 - 1.0))
    }
}

/// Two model images side by side must map onto the DiT's latent grid through the VAE.
pub fn check_geometry(
    preprocess: &Preprocess,
    vae: &wamachine_vae::Config,
    sizes: &wamachine_fastwam::config::Sizes,
) -> Result<()> {
    let s = vae.spatial_stride();
    let (h, w) = preprocess.size;
    if (h / s, 2 * w / s) != (sizes.latent_height, sizes.latent_width) || h % s != 0 || w % s != 0 {
        return Err(PolicyError::Usage(format!(
            "fastwam: two {h}×{w} cameras side by side give {}×{} latents with this VAE, the DiT expects {}×{}",
            h / s,
            2 * w / s,
            sizes.latent_height,
            sizes.latent_width
        )));
    }
    Ok(())
}

/// Everything Fast-WAM needs beyond the DiTs.
pub struct FastWamKit {
    pub model: FastWam,
    pub vae: Arc<WanVae>,
    pub text: TextStage<Umt5Encoder>,
    pub preprocess: Preprocess,
    pub proprio: MinMax,
    pub actions: MinMax,
    /// Actions executed per replan (10), for ψ's frame choice.
    pub replan_steps: usize,
    /// Control steps per decoded video frame (`action_video_freq_ratio` 4).
    pub video_ratio: usize,
    pub forecast: bool,
    pub device: Device,
}

impl FastWamKit {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: FastWam,
        vae: WanVae,
        tokenizer: TextTokenizer,
        encoder: Umt5Encoder,
        preprocess: Preprocess,
        stats: &DatasetStats,
        replan_steps: usize,
        device: &Device,
    ) -> Result<Self> {
        let cfg = model.config().clone();
        let proprio = stats.range(&["proprio"], cfg.proprio_dim)?;
        let actions = stats.range(&["action", "actions"], cfg.action.action_dim)?;
        check_geometry(&preprocess, vae.config(), &cfg.sizes)?;
        Ok(Self {
            model,
            vae: Arc::new(vae),
            text: TextStage::new(tokenizer, encoder),
            preprocess,
            proprio: MinMax::new(&proprio.min, &proprio.max)?,
            actions: MinMax::new(&actions.min, &actions.max)?,
            replan_steps,
            video_ratio: 4,
            forecast: true,
            device: device.clone(),
        })
    }
}

impl Kit for FastWamKit {
    type Pipeline = FastWamPipeline;

    fn id(&self) -> &'static str {
        "fastwam"
    }

    fn prompt(&self, instruction: &str) -> String {
        format!("{PROMPT}{instruction}")
    }

    fn embed(&mut self, prompt: &str) -> Result<Tensor> {
        self.text.embed(prompt)
    }

    fn text_encodes(&self) -> usize {
        self.text.encodes()
    }

    fn pipeline(&self, text: &Tensor, _prompt: &str, predictions: bool) -> Result<FastWamPipeline> {
        let (h, w) = self.preprocess.size;
        let inner =
            FastWamPolicy::new(self.model.clone(), text.clone(), [3, h, w]).with_action_stats(self.actions.clone());
        Ok(FastWamPipeline {
            inner,
            vae: self.vae.clone(),
            size: (h, w),
            frame_step: (self.replan_steps, self.video_ratio),
            forecast: self.forecast && predictions,
        })
    }

    fn preprocess(&self, raw: &RawObservation, index: u64) -> Result<Observation> {
        let mut obs = Observation::new(index);
        for camera in CAMERAS {
            let image = self.preprocess.image(raw.camera(camera, &CAMERAS, self.preprocess.raw)?)?;
            obs.insert(camera, image.to_chw(&self.device)?);
        }
        let dims = self.model.config().proprio_dim;
        check_state(&raw.state, dims)?;
        let state: Vec<f32> = self.proprio.normalize_proprio(&raw.state).into_iter().map(|v| v as f32).collect();
        obs.insert("state", Tensor::from_vec(state, dims, &self.device)?);
        Ok(obs)
    }
}

/// The Fast-WAM [`Pipeline`].
pub struct FastWamPipeline {
    inner: FastWamPolicy,
    vae: Arc<WanVae>,
    size: (usize, usize),
    /// (executed actions per replan, control steps per decoded frame)
    frame_step: (usize, usize),
    forecast: bool,
}

/// The decoded frame ψ uses out of `frames` when the next observation comes after
/// `replan_steps` actions and a decoded frame spans `ratio` control steps: the nearest to
/// `replan_steps / ratio`, ties to the later frame.
pub fn predicted_frame(replan_steps: usize, ratio: usize, frames: usize) -> usize {
    // round half up of replan_steps / ratio in integers
    ((2 * replan_steps + ratio) / (2 * ratio)).min(frames.saturating_sub(1))
}

impl Pipeline for FastWamPipeline {
    type Inner = FastWamPolicy;
    type Extra = ();

    fn inner(&self) -> &FastWamPolicy {
        &self.inner
    }

    fn observation_fields(&self) -> Vec<FieldSpec> {
        let (h, w) = self.size;
        vec![
            FieldSpec::new("primary", [3, h, w]),
            FieldSpec::new("wrist", [3, h, w]),
            FieldSpec::new("state", [self.inner.model().config().proprio_dim]),
        ]
    }

    fn encode(&self, observation: &Observation) -> ModelResult<(Observation, ())> {
        let s = &self.inner.model().config().sizes;
        let image = Tensor::cat(&[observation.get("primary")?, observation.get("wrist")?], 2)?;
        let latent = self.vae.encode(&image.unsqueeze(1)?.unsqueeze(0)?)?;
        let (_, _, t, h, w) = latent.dims5()?;
        if (t, h, w) != (1, s.latent_height, s.latent_width) {
            return Err(ModelError::msg(format!(
                "fastwam: the VAE gave a {t}×{h}×{w} latent, the DiT expects 1×{}×{}",
                s.latent_height, s.latent_width
            )));
        }
        let inner =
            Observation::new(observation.index).with("latent", latent).with("state", observation.get("state")?.clone());
        Ok((inner, ()))
    }

    fn forecast(&self, samples: &[BranchSample], _: &(), current: &Observation) -> ModelResult<Option<Observation>> {
        if !self.forecast {
            return Ok(None);
        }
        let video = samples.first().ok_or("no video sample")?.tracks[0].to_dtype(DType::F32)?;
        let decoded = self.vae.decode(&video)?;
        let i = predicted_frame(self.frame_step.0, self.frame_step.1, decoded.dim(2)?);
        let frame = decoded.narrow(2, i, 1)?.squeeze(2)?.squeeze(0)?;
        let w = self.size.1;
        Ok(Some(
            Observation::new(current.index + 1)
                .with("primary", frame.narrow(2, 0, w)?.contiguous()?)
                .with("wrist", frame.narrow(2, w, w)?.contiguous()?)
                .with("state", current.get("state")?.clone()),
        ))
    }

    /// Profile §5: primary and wrist RGB in [−1, 1] (weights = pixel counts in the profile).
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        ["primary", "wrist"]
            .iter()
            .map(|c| {
                Ok(ScoreInput {
                    name: c.to_string(),
                    predicted: predicted.get(c)?.to_dtype(DType::F32)?,
                    real: real.get(c)?.to_dtype(DType::F32)?,
                    delta: None,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_decoded_frame() {
        // LIBERO: next observation at step 10, frames every 4 steps → 2.5 → frame 3 (step 12)
        assert_eq!(predicted_frame(10, 4, 9), 3);
        assert_eq!(predicted_frame(9, 4, 9), 2);
        assert_eq!(predicted_frame(11, 4, 9), 3);
        // tiny (2 of 8 actions): 0.5 → frame 1; never past the last frame
        assert_eq!(predicted_frame(2, 4, 9), 1);
        assert_eq!(predicted_frame(100, 4, 9), 8);
    }

    #[test]
    fn full_size_geometry() {
        // 224 × 448 / 16 = 14 × 28 latents (spec §6.3)
        let v = wamachine_vae::Config::wan22();
        check_geometry(&Preprocess::libero(), &v, &wamachine_fastwam::config::Config::libero().sizes).unwrap();
        check_geometry(&Preprocess { raw: (72, 72), size: (64, 64) }, &v, &crate::tiny::fastwam_config().sizes)
            .unwrap();
        let bad = Preprocess { raw: (256, 256), size: (256, 256) };
        assert!(check_geometry(&bad, &v, &wamachine_fastwam::config::Config::libero().sizes).is_err());
    }

    #[test]
    fn rotate_then_scale() {
        let p = Preprocess { raw: (1, 2), size: (1, 2) };
        let im = Image::new(1, 2, 3, vec![0.0, 0.0, 0.0, 255.0, 127.5, 51.0]).unwrap();
        let out = p.image(&im).unwrap();
        assert_eq!(out.data(), &[1.0, 0.0, 51.0 * 2.0 / 255.0 - 1.0, -1.0, -1.0, -1.0]);
    }

    #[test]
    fn non_square_renders_are_center_cropped() {
        // 2×4 → 2×2: the middle two columns (after the rotation)
        let p = Preprocess { raw: (2, 4), size: (2, 2) };
        let im = Image::new(2, 4, 1, (0..8).map(|v| v as f32 * 51.0 / 2.0).collect()).unwrap();
        let rot: Vec<f32> = im.rotate_180().data().to_vec();
        let out = p.image(&im).unwrap();
        let want: Vec<f32> = [rot[1], rot[2], rot[5], rot[6]].iter().map(|v| v * 2.0 / 255.0 - 1.0).collect();
        assert_eq!(out.data(), want.as_slice());
    }
}
