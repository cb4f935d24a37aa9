//! Cosmos Policy on LIBERO: raw cameras + proprio → DiT input → actions (spec
//! `cosmos-policy.md` §6).
//!
//! **Images** (cameras `primary` = agentview, `wrist` = eye-in-hand, rendered 256×256): flipped
//! vertically, resized to 224×224, center-cropped to ⌊224·√0.9⌋ = 212 and resized back to 224
//! (antialiased bilinear, [`Image::resize`]), scaled `p/127.5 − 1`. The spec's JPEG round trip at
//! quality 95 is **not** applied (no JPEG codec in the workspace; it is a lossy re-encoding whose
//! bytes depend on the encoder, so no Rust codec would reproduce PIL's bit for bit).
//!
//! **State**: the 9-D proprio (gripper qpos 2, EEF position 3, quaternion 4) mapped to [−1, 1]
//! with `proprio_min` / `proprio_max` of `libero_dataset_statistics.json`; actions un-normalized
//! with `actions_min` / `actions_max`.
//!
//! **VAE input**: a `[1, 3, 1 + 4k, 224, 224]` video — one blank frame, then 4 identical frames
//! per latent slot: 1 blank (proprio), 4 × wrist, 4 × primary (the layout's frames); "blank" is
//! the value 0 in the [−1, 1] model-input space. k = 3 gives the 4 conditioning latents. With
//! Observation Rebinding on, two more blank slots are encoded (k = 5): their latents are the
//! "pre-injection latents" of frames 4 and 5 that ψ puts back before decoding (the VAE is causal,
//! so the conditioning latents are unchanged).
//!
//! **ψ (OR prediction)**, while the actions execute: the current observation's video is encoded
//! through two more blank slots (k = 5) — their latents are the "pre-injection latents" of frames
//! 4 and 5 (the VAE is causal, so the first 4 equal the conditioning latents: the end-to-end
//! tests check native = stateful bit for bit); the final sample with frames 0, 1, 4, 5 replaced
//! by them is VAE-decoded up to the last future image frame; the predicted wrist / primary images
//! are the **last** pixel frame of latent slots 6 / 7 (pixel frames 24 / 28; the spec does not
//! say which of the 4 identical frames — the last has the most causal context); the predicted
//! state is the future-proprio readout of frame 5 (already in [−1, 1]). OR compares images in
//! 0..255 (profile scale 255) and the state in [−1, 1].

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use wamachine_cosmos::libero::MinMax as CosmosMinMax;
use wamachine_cosmos::stateful::CosmosPolicy;
use wamachine_cosmos::{Denoiser, Layout};
use wamachine_stateful::{BranchSample, FieldSpec, ModelError, ModelResult, Observation, ScoreInput};
use wamachine_text::{T5Encoder, TextTokenizer};
use wamachine_vae::WanVae;

use crate::error::{PolicyError, Result};
use crate::image::Image;
use crate::observation::RawObservation;
use crate::pixels::Pipeline;
use crate::policy::{Kit, TextStage};
use crate::stats::{check_state, DatasetStats, Range};

/// Camera names of a raw Cosmos observation.
pub const CAMERAS: [&str; 2] = ["primary", "wrist"];

/// Image preprocessing of Cosmos Policy.
#[derive(Clone, Debug, PartialEq)]
pub struct Preprocess {
    /// Rendered camera size (H, W).
    pub raw: (usize, usize),
    /// Model image side (224).
    pub size: usize,
    /// Center-crop side before resizing back (⌊size·√0.9⌋ = 212).
    pub crop: usize,
    /// Flip rows first (LIBERO's renderer is upside down).
    pub flip: bool,
}

impl Preprocess {
    /// LIBERO: 256×256 renders, 224 model images, 212 crop.
    pub fn libero() -> Self {
        Self::new((256, 256), 224)
    }

    /// `raw` renders to `size` model images, crop ⌊size·√0.9⌋.
    pub fn new(raw: (usize, usize), size: usize) -> Self {
        Self { raw, size, crop: (size as f64 * 0.9f64.sqrt()) as usize, flip: true }
    }

    /// One camera: flip, resize, center crop, resize back, scale to [−1, 1]: `[3, size, size]`.
    pub fn image(&self, image: &Image) -> Result<Image> {
        let im = if self.flip { image.flip_vertical() } else { image.clone() };
        let im = im.resize(self.size, self.size)?.center_crop(self.crop, self.crop)?.resize(self.size, self.size)?;
        Ok(im.map(|p| p / 127.5 - 1.0))
    }
}

/// Min/max normalization of Cosmos (spec §6): `2·(x − min)/(max − min) − 1`.
#[derive(Clone, Debug, PartialEq)]
pub struct Stats {
    pub proprio: Range,
    pub actions: Range,
}

impl Stats {
    /// `proprio_*` and `actions_*` of `libero_dataset_statistics.json`.
    pub fn from_file(stats: &DatasetStats, layout: &Layout) -> Result<Self> {
        let s = Self {
            proprio: stats.range(&["proprio"], layout.proprio_dim)?,
            actions: stats.range(&["actions"], layout.action_dim)?,
        };
        if let Some(i) = s.proprio.span().iter().position(|r| *r <= 0.0) {
            return Err(PolicyError::stats(stats.source(), format!("proprio dimension {i} has max = min")));
        }
        Ok(s)
    }

    pub fn normalize_proprio(&self, x: &[f64]) -> Vec<f32> {
        x.iter()
            .zip(self.proprio.min.iter().zip(&self.proprio.max))
            .map(|(x, (lo, hi))| (2.0 * (x - lo) / (hi - lo) - 1.0) as f32)
            .collect()
    }

    fn actions(&self) -> CosmosMinMax {
        let f = |v: &[f64]| v.iter().map(|x| *x as f32).collect();
        CosmosMinMax { min: f(&self.actions.min), max: f(&self.actions.max) }
    }
}

/// Model images must map onto the layout's latent grid through the VAE.
pub fn check_geometry(preprocess: &Preprocess, vae: &wamachine_vae::Config, layout: &Layout) -> Result<()> {
    let s = vae.spatial_stride();
    if preprocess.size != layout.latent_height * s || preprocess.size != layout.latent_width * s {
        return Err(PolicyError::Usage(format!(
            "cosmos: {0}×{0} images give {1}×{1} latents with this VAE, the DiT expects {2}×{3}",
            preprocess.size,
            preprocess.size / s,
            layout.latent_height,
            layout.latent_width
        )));
    }
    Ok(())
}

/// Everything Cosmos needs beyond the DiT.
pub struct CosmosKit {
    pub denoiser: Denoiser,
    pub vae: Arc<WanVae>,
    pub text: TextStage<T5Encoder>,
    pub preprocess: Preprocess,
    pub stats: Stats,
    /// Decode predicted frames for Observation Rebinding (off: episodes run without ψ).
    pub forecast: bool,
    pub device: Device,
}

impl CosmosKit {
    pub fn new(
        denoiser: Denoiser,
        vae: WanVae,
        tokenizer: TextTokenizer,
        encoder: T5Encoder,
        preprocess: Preprocess,
        stats: &DatasetStats,
    ) -> Result<Self> {
        let layout = denoiser.layout().clone();
        let stats = Stats::from_file(stats, &layout)?;
        check_geometry(&preprocess, vae.config(), &layout)?;
        let device = denoiser.dit().device().clone();
        Ok(Self {
            denoiser,
            vae: Arc::new(vae),
            text: TextStage::new(tokenizer, encoder),
            preprocess,
            stats,
            forecast: true,
            device,
        })
    }
}

impl Kit for CosmosKit {
    type Pipeline = CosmosPipeline;

    fn id(&self) -> &'static str {
        "cosmos"
    }

    /// The task string as is (the shipped T5 embeddings are keyed by it).
    fn prompt(&self, instruction: &str) -> String {
        instruction.to_string()
    }

    fn embed(&mut self, prompt: &str) -> Result<Tensor> {
        self.text.embed(prompt)
    }

    fn text_encodes(&self) -> usize {
        self.text.encodes()
    }

    fn pipeline(&self, text: &Tensor, _prompt: &str, predictions: bool) -> Result<CosmosPipeline> {
        let s = self.preprocess.size;
        let inner =
            CosmosPolicy::new(self.denoiser.clone(), text.clone(), [3, s, s]).with_action_stats(self.stats.actions());
        Ok(CosmosPipeline { inner, vae: self.vae.clone(), forecast: self.forecast && predictions, size: s })
    }

    fn preprocess(&self, raw: &RawObservation, index: u64) -> Result<Observation> {
        let layout = self.denoiser.layout();
        let mut obs = Observation::new(index);
        for camera in CAMERAS {
            let image = self.preprocess.image(raw.camera(camera, &CAMERAS, self.preprocess.raw)?)?;
            obs.insert(camera, image.to_chw(&self.device)?);
        }
        check_state(&raw.state, layout.proprio_dim)?;
        let state = self.stats.normalize_proprio(&raw.state);
        obs.insert("state", Tensor::from_vec(state, layout.proprio_dim, &self.device)?);
        Ok(obs)
    }
}

/// The Cosmos [`Pipeline`]: VAE encode of the conditioning video, ψ from the decoded future frames.
pub struct CosmosPipeline {
    inner: CosmosPolicy,
    vae: Arc<WanVae>,
    forecast: bool,
    size: usize,
}

impl CosmosPipeline {
    fn layout(&self) -> &Layout {
        self.inner.denoiser().layout()
    }

    /// The pixel video of an observation: a blank frame, then 4 frames per latent slot `1..slots`.
    fn video(&self, observation: &Observation, slots: usize) -> ModelResult<Tensor> {
        let layout = self.layout();
        let primary = observation.get("primary")?;
        let wrist = observation.get("wrist")?;
        let blank = primary.zeros_like()?;
        let mut frames = vec![blank.clone()];
        for slot in 1..slots {
            let content = if Some(slot) == layout.wrist_frame {
                wrist
            } else if Some(slot) == layout.primary_frame {
                primary
            } else {
                &blank
            };
            frames.extend(std::iter::repeat_n(content.clone(), 4));
        }
        Ok(Tensor::stack(&frames, 1)?.unsqueeze(0)?)
    }

    /// Latent slots ψ encodes: the conditioning frames plus the action and future-proprio slots,
    /// whose latents of the blank frames are the "pre-injection latents" of the readout.
    fn forecast_slots(&self) -> usize {
        let layout = self.layout();
        let mut n = layout.conditioning_frames;
        for f in [Some(layout.action_frame), layout.future_proprio_frame, layout.proprio_frame].into_iter().flatten() {
            n = n.max(f + 1);
        }
        n
    }
}

impl Pipeline for CosmosPipeline {
    type Inner = CosmosPolicy;
    type Extra = ();

    fn inner(&self) -> &CosmosPolicy {
        &self.inner
    }

    fn observation_fields(&self) -> Vec<FieldSpec> {
        let s = self.size;
        vec![
            FieldSpec::new("primary", [3, s, s]),
            FieldSpec::new("wrist", [3, s, s]),
            FieldSpec::new("state", [self.layout().proprio_dim]),
        ]
    }

    fn encode(&self, observation: &Observation) -> ModelResult<(Observation, ())> {
        let layout = self.layout();
        let slots = layout.conditioning_frames;
        let latents = self.vae.encode(&self.video(observation, slots)?)?;
        let (_, _, t, h, w) = latents.dims5()?;
        if (t, h, w) != (slots, layout.latent_height, layout.latent_width) {
            return Err(ModelError::msg(format!(
                "cosmos: the VAE gave latents of {t}×{h}×{w}, the layout needs {slots}×{}×{}",
                layout.latent_height, layout.latent_width
            )));
        }
        let inner = Observation::new(observation.index)
            .with("latents", latents)
            .with("state", observation.get("state")?.clone());
        Ok((inner, ()))
    }

    fn forecast(&self, samples: &[BranchSample], _: &(), current: &Observation) -> ModelResult<Option<Observation>> {
        if !self.forecast {
            return Ok(None);
        }
        let layout = self.layout();
        let (Some(fw), Some(fp)) = (layout.future_wrist_frame, layout.future_primary_frame) else {
            return Ok(None);
        };
        let sample = samples.first().ok_or("no sample")?.tracks[0].to_dtype(DType::F32)?;
        // the pre-injection latents: the current observation's video through the blank action
        // and future-proprio slots (off the O2A path: ψ runs while the actions execute; the VAE
        // is causal, so its first slots equal the conditioning latents of the replan)
        let z = self.vae.encode(&self.video(current, self.forecast_slots())?)?;
        // spec §6 readout: pre-injection latents back on frames 0, 1, 4, 5; decode up to the
        // last future image slot (the VAE is causal, later frames do not matter)
        let keep = [Some(0), layout.proprio_frame, Some(layout.action_frame), layout.future_proprio_frame];
        let upto = fw.max(fp) + 1;
        let z_frames = z.dim(2)?;
        let frames = (0..upto)
            .map(|k| if keep.contains(&Some(k)) && k < z_frames { z.narrow(2, k, 1) } else { sample.narrow(2, k, 1) })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let video = self.vae.decode(&Tensor::cat(&frames, 2)?)?;
        let frame = |slot: usize| -> ModelResult<Tensor> { Ok(video.narrow(2, 4 * slot, 1)?.squeeze(2)?.squeeze(0)?) };
        let mut predicted = Observation::new(current.index + 1).with("wrist", frame(fw)?).with("primary", frame(fp)?);
        let state = match layout.read_future_proprio(&sample)? {
            Some(p) => p.squeeze(0)?,
            None => current.get("state")?.clone(),
        };
        predicted.insert("state", state);
        Ok(Some(predicted))
    }

    /// Profile §5: state in [−1, 1] (scale 1), images as 0..255 (scale 255).
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        let pixels = |t: &Tensor| -> ModelResult<Tensor> { Ok(((t.to_dtype(DType::F32)? + 1.0)? * 127.5)?) };
        let mut out = vec![ScoreInput {
            name: "state".into(),
            predicted: predicted.get("state")?.to_dtype(DType::F32)?,
            real: real.get("state")?.to_dtype(DType::F32)?,
            delta: None,
        }];
        for camera in ["primary", "wrist"] {
            out.push(ScoreInput {
                name: camera.into(),
                predicted: pixels(predicted.get(camera)?)?,
                real: pixels(real.get(camera)?)?,
                delta: None,
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gray2(v: [f32; 4]) -> Image {
        // 2×2 RGB with the same value in every channel
        Image::new(2, 2, 3, v.iter().flat_map(|x| [*x; 3]).collect()).unwrap()
    }

    #[test]
    fn flip_then_scale_to_unit_range() {
        // no resize (2 → 2), full-size crop: only the flip and p/127.5 − 1
        let p = Preprocess { raw: (2, 2), size: 2, crop: 2, flip: true };
        let out = p.image(&gray2([0.0, 255.0, 127.5, 51.0])).unwrap();
        let red: Vec<f32> = out.data().iter().step_by(3).copied().collect();
        assert_eq!(red, vec![0.0, 51.0 / 127.5 - 1.0, -1.0, 1.0]);
    }

    #[test]
    fn crop_then_resize_back() {
        // 4×4 → size 4, crop 2: the centered 2×2 block upscaled with half-pixel bilinear
        let p = Preprocess { raw: (4, 4), size: 4, crop: 2, flip: false };
        let v: Vec<f32> = (0..16).flat_map(|i| [i as f32 * 10.0; 3]).collect();
        let out = p.image(&Image::new(4, 4, 3, v).unwrap()).unwrap();
        // center block [[50, 60], [90, 100]]; row 0 of the upscale: 50, 52.5, 57.5, 60
        let row0: Vec<f32> = (0..4).map(|x| (out.at(0, x, 0) + 1.0) * 127.5).collect();
        for (a, b) in row0.iter().zip([50.0, 52.5, 57.5, 60.0]) {
            assert!((a - b).abs() < 1e-3, "{row0:?}");
        }
        // LIBERO numbers: 224 → crop ⌊224·√0.9⌋ = 212
        assert_eq!(Preprocess::libero().crop, 212);
    }

    #[test]
    fn libero_render_to_model_image() {
        // 256×256 render → 224×224 in [−1, 1]; a constant render stays constant
        let out = Preprocess::libero().image(&Image::filled(256, 256, 3, 255.0)).unwrap();
        assert_eq!((out.height(), out.width(), out.channels()), (224, 224, 3));
        assert!(out.data().iter().all(|v| (v - 1.0).abs() < 1e-5));
        // the top rows of the render end up at the bottom (a band wider than the crop margin)
        let mut data = vec![0.0; 256 * 256 * 3];
        data[..32 * 256 * 3].iter_mut().for_each(|v| *v = 255.0);
        let out = Preprocess::libero().image(&Image::new(256, 256, 3, data).unwrap()).unwrap();
        assert_eq!((out.at(223, 100, 0), out.at(0, 100, 0)), (1.0, -1.0));
    }

    #[test]
    fn full_size_geometry() {
        // 224 / 8 = 28 latents (spec §6), the tiny one 32 / 8 = 4; a mismatch is named
        let v = wamachine_vae::Config::wan21();
        check_geometry(&Preprocess::libero(), &v, &Layout::libero()).unwrap();
        check_geometry(&Preprocess::new((40, 40), 32), &v, &crate::tiny::cosmos_config().layout).unwrap();
        let e = check_geometry(&Preprocess::new((256, 256), 256), &v, &Layout::libero()).unwrap_err().to_string();
        assert!(e.contains("32×32 latents") && e.contains("28×28"), "{e}");
    }
}
