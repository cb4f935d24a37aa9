//! Cosmos Policy's adapter ([`CosmosAdapter`]): LIBERO cameras + proprio → the joint latent of
//! the [`Denoiser`] → actions (spec `cosmos-policy.md` §6), one joint branch with one `Joint`
//! stream and one track (the joint latent `[1, C, T, H, W]`, time axis 2, RES 2ab on the Karras
//! schedule). Its steps are exactly the native sampler's ([`wamachine_cosmos::sampler`]).
//!
//! **Encoders** ([`CosmosEncoder`]):
//! - `Vae` (Cosmos Policy): the cameras `primary` (agentview) and `wrist` (eye-in-hand),
//!   rendered 256×256, are flipped vertically, resized to 224×224, center-cropped to
//!   ⌊224·√0.9⌋ = 212 and resized back (antialiased bilinear), scaled `p/127.5 − 1`
//!   ([`Preprocess`]). The spec's JPEG round trip at quality 95 is **not** applied (its bytes depend
//!   on the encoder; no Rust codec reproduces PIL's). The Wan2.1 VAE encodes a
//!   `[1, 3, 1 + 4k, 224, 224]` video: one blank frame, then 4 identical frames per latent slot —
//!   1 blank (proprio), 4 × wrist, 4 × primary; "blank" is 0 in the [−1, 1] space; k = 3 gives
//!   the 4 conditioning latents. Frame 0 and the proprio slot are blank at every observation:
//!   the VAE's causal state after them is encoded once per image size and device
//!   ([`WanVae::encode_prefix`]) and each observation encodes only the camera frames after it
//!   ([`WanVae::encode_resume`]), with the latents of the whole video (exactly).
//! - `Dct` (the models trained on the reacher, `crates/sim`): camera frames in [0, 1] as
//!   rendered, each coded by the block DCT ([`crate::dct`]) into its latent slot.
//!
//! **State**: the proprio mapped to [−1, 1] with `proprio_min` / `proprio_max` of the dataset
//! statistics ([`Stats`]; LIBERO: gripper qpos 2, EEF position 3, quaternion 4) and injected
//! into the proprio frame; actions un-normalized with `actions_min` / `actions_max`. Without
//! statistics (the reacher: its state is already in [−1, 1]) both pass through.
//!
//! **ψ (OR prediction)**, while the actions execute:
//! - `Vae`: the current observation's video is encoded through two more blank slots (k = 5):
//!   their latents are the "pre-injection latents" of frames 4 and 5 (the VAE is causal, so the
//!   first 4 equal the conditioning latents); the final sample with frames 0, 1, 4, 5 replaced by
//!   them is decoded up to the last future image frame; the predicted wrist / primary images are
//!   the **last** pixel frame of latent slots 6 / 7 (pixel frames 24 / 28; the spec does not say
//!   which of the 4 identical frames — the last has the most causal context).
//! - `Dct`: the generated future wrist / primary latent frames are the predicted conditioning
//!   latents as they are (no decode / encode round trip), their decoded images the predicted
//!   camera frames.
//!
//! In both the predicted state is the future-proprio readout (clamped to [−1, 1] for `Dct`).
//! OR compares the state in [−1, 1] (profile scale 1) and the images in 0..255 (scale 255).
//!
//! **Latent level** (no encoder, [`CosmosAdapter::new`]): observations carry `latents`
//! `[1, C, T_c, H, W]` (the clean conditioning latents), `state` `[proprio_dim]`, and `primary`
//! / `wrist` images compared as they are by the OR score: the entry point of the golden-config
//! tests.

use std::ops::Range;
use std::sync::{Arc, Mutex, PoisonError};

use candle_core::{DType, Device, DeviceLocation, Tensor};
use wamachine_core::segments::SegmentGraphs;
use wamachine_core::{Hidden, SplitDit, Stream};
use wamachine_cosmos::{
    Condition, Denoiser, DenoiserCondition, DenoiserContext, Layout, MinMax, NoisyLatent, StepContext,
};
use wamachine_solver::{KarrasConfig, ResMultistep, SchedulePrecision, Solver};
use wamachine_stateful::{
    score_every_field, BranchSample, BranchSpec, FieldSpec, FieldTokens, ModelError, ModelResult, ModelSpec,
    Observation, ScoreInput, StepInput, TokenMap, TrackSpec, WamModel,
};
use wamachine_vae::{EncodeState, WanVae};

use crate::adapter::{Adapter, Camera, RawInputs};
use crate::dct::DctCodec;
use crate::error::{PolicyError, Result};
use crate::image::Image;
use crate::observation::RawObservation;
use crate::stats::{check_state, DatasetStats, Range as StatRange};

/// Camera names of a raw Cosmos observation.
pub const CAMERAS: [&str; 2] = ["primary", "wrist"];

/// Image preprocessing of Cosmos Policy (the VAE encoder's).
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

    /// One camera: flip, resize, center crop, resize back, scale to [−1, 1]: `[size, size, 3]`.
    pub fn image(&self, image: &Image) -> Result<Image> {
        let im = if self.flip { image.flip_vertical() } else { image.clone() };
        let im = im.resize(self.size, self.size)?.center_crop(self.crop, self.crop)?.resize(self.size, self.size)?;
        Ok(im.map(|p| p / 127.5 - 1.0))
    }
}

/// Min/max normalization of Cosmos (spec §6): `2·(x − min)/(max − min) − 1`.
#[derive(Clone, Debug, PartialEq)]
pub struct Stats {
    pub proprio: StatRange,
    pub actions: StatRange,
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

    fn actions(&self) -> MinMax {
        let f = |v: &[f64]| v.iter().map(|x| *x as f32).collect();
        MinMax { min: f(&self.actions.min), max: f(&self.actions.max) }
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

/// How camera frames become conditioning latents.
#[derive(Clone)]
pub enum CosmosEncoder {
    /// The Wan2.1 VAE over the conditioning video, with LIBERO preprocessing.
    Vae { vae: Arc<WanVae>, preprocess: Preprocess },
    /// The block-DCT code of each frame (frames in [0, 1], already at the code's size).
    Dct(Arc<DctCodec>),
}

impl CosmosEncoder {
    /// The camera size (H, W) the model's evaluation renders.
    fn raw_size(&self) -> (usize, usize) {
        match self {
            CosmosEncoder::Vae { preprocess, .. } => preprocess.raw,
            CosmosEncoder::Dct(codec) => (codec.image_size(), codec.image_size()),
        }
    }

    /// The model image side.
    fn size(&self) -> usize {
        match self {
            CosmosEncoder::Vae { preprocess, .. } => preprocess.size,
            CosmosEncoder::Dct(codec) => codec.image_size(),
        }
    }

    /// The value range of raw frames (8-bit cameras: 255; rendered [0, 1] frames: 1).
    fn frame_max(&self) -> f32 {
        match self {
            CosmosEncoder::Vae { .. } => 255.0,
            CosmosEncoder::Dct(_) => 1.0,
        }
    }

    /// One raw camera frame of any size → the model image `[size, size, 3]`.
    fn preprocess(&self, image: &Image) -> Result<Image> {
        match self {
            CosmosEncoder::Vae { preprocess, .. } => preprocess.image(image),
            CosmosEncoder::Dct(codec) => image.resize(codec.image_size(), codec.image_size()),
        }
    }

    /// A model image `[3, h, w]` in 0..255 (the OR score's image space).
    fn pixels(&self, t: &Tensor) -> ModelResult<Tensor> {
        let t = t.to_dtype(DType::F32)?;
        Ok(match self {
            CosmosEncoder::Vae { .. } => ((t + 1.0)? * 127.5)?,
            CosmosEncoder::Dct(_) => (t * 255.0)?,
        })
    }
}

/// What the VAE conditioning video's blank prefix is encoded for: its latent slots and the
/// image size and device (the dtype is the VAE's).
#[derive(Clone, Debug, PartialEq)]
struct PrefixKey {
    slots: usize,
    size: (usize, usize),
    device: DeviceLocation,
}

/// The latents of a blank prefix and the VAE's causal state after it.
struct Prefix {
    latents: Tensor,
    state: EncodeState,
}

/// The blank prefix of the VAE conditioning video per [`PrefixKey`], encoded on first use and
/// shared by every clone of the adapter (forked policies on other threads included).
#[derive(Default)]
struct BlankPrefix {
    entries: Mutex<Vec<(PrefixKey, Arc<Prefix>)>>,
}

impl BlankPrefix {
    /// The entry of `key`, from `encode` on first use; the lock is held while it runs, so
    /// concurrent first uses wait for one encode.
    fn get(&self, key: PrefixKey, encode: impl FnOnce() -> ModelResult<Prefix>) -> ModelResult<Arc<Prefix>> {
        let mut entries = self.entries.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some((_, entry)) = entries.iter().find(|(k, _)| *k == key) {
            return Ok(entry.clone());
        }
        let entry = Arc::new(encode()?);
        entries.push((key, entry.clone()));
        Ok(entry)
    }
}

/// The first latent slot of the video (`1..slots`) that shows a camera: frame 0 and the slots
/// before it are blank at every observation.
fn first_camera_slot(layout: &Layout, slots: usize) -> Option<usize> {
    [layout.wrist_frame, layout.primary_frame].into_iter().flatten().filter(|s| (1..slots).contains(s)).min()
}

/// Cosmos Policy as a [`WamModel`] (module docs).
#[derive(Clone)]
pub struct CosmosAdapter {
    denoiser: Denoiser,
    encoder: Option<CosmosEncoder>,
    /// The VAE encoder's blank prefix (module docs), emptied with every new encoder.
    blank_prefix: Arc<BlankPrefix>,
    text: Option<Tensor>,
    stats: Option<Stats>,
    karras: KarrasConfig,
    spec: ModelSpec,
    inputs: RawInputs,
    graphs: SegmentGraphs<StepContext, Condition>,
}

impl CosmosAdapter {
    /// The latent-level adapter (module docs): observations carry `latents`, `state` and the
    /// `primary` / `wrist` images of shape `image` the OR score compares.
    pub fn new(denoiser: Denoiser, image: [usize; 3]) -> Self {
        let cfg = denoiser.dit().config().clone();
        let layout = &cfg.layout;
        let (b, c, t, h, w) = layout.latent_shape(&cfg, 1);
        let spec = ModelSpec {
            id: "cosmos".into(),
            branches: vec![BranchSpec {
                name: "joint".into(),
                streams: vec![Stream::Joint],
                num_layers: cfg.num_blocks,
                num_stages: cfg.sampler.num_stages,
                tracks: vec![TrackSpec::new("joint", [b, c, t, h, w], 2)],
                prepare_layers: 0,
            }],
            observation: vec![
                FieldSpec::new("latents", [1, c, layout.conditioning_frames, h, w]),
                FieldSpec::new("state", [layout.proprio_dim]),
                FieldSpec::new("primary", image),
                FieldSpec::new("wrist", image),
            ],
            device: denoiser.dit().device().clone(),
        };
        let inputs = RawInputs { cameras: Vec::new(), state_dim: layout.proprio_dim, frame_max: 255.0 };
        Self {
            karras: cfg.sampler.karras(),
            denoiser,
            encoder: None,
            blank_prefix: Arc::default(),
            text: None,
            stats: None,
            spec,
            inputs,
            graphs: SegmentGraphs::new(false, &Device::Cpu),
        }
    }

    /// The pixel road: camera frames through `encoder` (their geometry checked against the
    /// latent grid); observations are then model images and the state.
    pub fn with_encoder(mut self, encoder: CosmosEncoder) -> Result<Self> {
        let layout = self.denoiser.layout().clone();
        if let CosmosEncoder::Vae { vae, preprocess } = &encoder {
            check_geometry(preprocess, vae.config(), &layout)?;
        }
        let s = encoder.size();
        self.spec.observation = vec![
            FieldSpec::new("primary", [3, s, s]),
            FieldSpec::new("wrist", [3, s, s]),
            FieldSpec::new("state", [layout.proprio_dim]),
        ];
        let raw = encoder.raw_size();
        self.inputs = RawInputs {
            cameras: CAMERAS.iter().map(|name| Camera { name: name.to_string(), size: raw }).collect(),
            state_dim: layout.proprio_dim,
            frame_max: encoder.frame_max(),
        };
        self.encoder = Some(encoder);
        self.blank_prefix = Arc::default();
        Ok(self)
    }

    /// Normalizes the proprio and un-normalizes the actions with the dataset statistics.
    pub fn with_stats(mut self, stats: &DatasetStats) -> Result<Self> {
        self.stats = Some(Stats::from_file(stats, self.denoiser.layout())?);
        Ok(self)
    }

    /// The instruction's T5 embedding `[1, M, Dc]` (what [`Adapter::with_instruction`] binds).
    pub fn with_text(mut self, text: Tensor) -> Self {
        self.text = Some(text);
        self
    }

    /// On a CUDA device, runs every block segment as a CUDA graph captured at its first call
    /// ([`wamachine_core::graphs`]): eager, the host launches a block's ~31 kernels more slowly
    /// than its small ones run, and the GPU waits. A no-op on the CPU and in builds without the
    /// `cuda` feature.
    pub fn with_cuda_graphs(mut self, on: bool) -> Self {
        self.graphs = SegmentGraphs::new(on, &self.spec.device);
        self
    }

    /// Whether the block segments run as CUDA graphs.
    pub fn cuda_graphs(&self) -> bool {
        self.graphs.is_on()
    }

    /// The schedule's rounding (bf16 time inputs for the official bf16 inference).
    pub fn with_precision(mut self, precision: SchedulePrecision) -> Self {
        self.karras = self.karras.with_precision(precision);
        self
    }

    pub fn denoiser(&self) -> &Denoiser {
        &self.denoiser
    }

    pub fn encoder(&self) -> Option<&CosmosEncoder> {
        self.encoder.as_ref()
    }

    fn layout(&self) -> &Layout {
        self.denoiser.layout()
    }

    /// The solver of a replan (finite check off: the engine checks every output itself).
    pub fn replan_solver(&self) -> wamachine_solver::Result<ResMultistep> {
        Ok(ResMultistep::new(self.karras)?.with_finite_check(false))
    }

    /// The clean latents `g` `[1, C, T, H, W]`: the conditioning `latents`, zeros on the
    /// generated frames, the proprio `state` injected into its frame.
    pub fn clean_latents(&self, latents: &Tensor, state: &Tensor) -> ModelResult<Tensor> {
        let cfg = self.denoiser.dit().config();
        let layout = &cfg.layout;
        let (_, c, t, h, w) = layout.latent_shape(cfg, 1);
        let tc = layout.conditioning_frames;
        if latents.dims() != [1, c, tc, h, w] {
            return Err(ModelError::msg(format!(
                "cosmos: conditioning latents are {:?}, expected [1, {c}, {tc}, {h}, {w}]",
                latents.dims()
            )));
        }
        let zeros = Tensor::zeros((1, c, t - tc, h, w), DType::F32, latents.device())?;
        let mut clean = Tensor::cat(&[&latents.to_dtype(DType::F32)?, &zeros], 2)?;
        if let Some(frame) = layout.proprio_frame {
            let state = state.to_dtype(DType::F32)?;
            clean = layout.inject(&clean, frame, &state.reshape((1, layout.proprio_dim))?)?;
        }
        Ok(clean)
    }

    /// The conditioning latents of an observation: its `latents` if it carries them (latent
    /// level, or a ψ that predicts latents), else the encoder's code of its cameras.
    fn conditioning(&self, observation: &Observation) -> ModelResult<Tensor> {
        if let Ok(latents) = observation.get("latents") {
            return Ok(latents.clone());
        }
        match self.encoder.as_ref().ok_or("cosmos: a latent-level adapter needs `latents`")? {
            CosmosEncoder::Vae { vae, .. } => self.vae_latents(vae, observation),
            CosmosEncoder::Dct(codec) => {
                let code = |name: &str| -> ModelResult<Vec<f32>> {
                    Ok(codec.encode_image(&Image::from_chw(observation.get(name)?).map_err(crate::error::model_err)?))
                };
                let state = observation.get("state")?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
                let buf = codec.conditioning(&state, &code("wrist")?, &code("primary")?);
                Ok(codec.conditioning_latents(buf, observation.get("state")?.device())?)
            }
        }
    }

    /// The pixel video of an observation over the latent slots `slots`: slot 0 is one blank
    /// frame, every later slot 4 frames.
    fn video(&self, observation: &Observation, slots: Range<usize>) -> ModelResult<Tensor> {
        let layout = self.layout();
        let primary = observation.get("primary")?;
        let wrist = observation.get("wrist")?;
        let blank = primary.zeros_like()?;
        let mut frames = Vec::new();
        for slot in slots {
            let content = match slot {
                0 => &blank,
                s if Some(s) == layout.wrist_frame => wrist,
                s if Some(s) == layout.primary_frame => primary,
                _ => &blank,
            };
            frames.extend(std::iter::repeat_n(content.clone(), if slot == 0 { 1 } else { 4 }));
        }
        Ok(Tensor::stack(&frames, 1)?.unsqueeze(0)?)
    }

    /// The VAE latents of an observation's video over the latent slots `0..slots`: the blank
    /// prefix's from [`BlankPrefix`], the rest encoded after its state; equal to encoding the
    /// whole video. Without a camera slot the whole video is encoded.
    fn vae_encode(&self, vae: &WanVae, observation: &Observation, slots: usize) -> ModelResult<Tensor> {
        let Some(first) = first_camera_slot(self.layout(), slots) else {
            return Ok(vae.encode(&self.video(observation, 0..slots)?)?);
        };
        let rest = self.video(observation, first..slots)?;
        let (_, _, _, h, w) = rest.dims5()?;
        let key = PrefixKey { slots: first, size: (h, w), device: rest.device().location() };
        let prefix = self.blank_prefix.get(key, || {
            let (latents, state) = vae.encode_prefix(&self.video(observation, 0..first)?)?;
            Ok(Prefix { latents, state })
        })?;
        let (tail, _) = vae.encode_resume(&prefix.state, &rest)?;
        Ok(Tensor::cat(&[&prefix.latents, &tail], 2)?)
    }

    /// The VAE's conditioning latents, checked against the layout.
    fn vae_latents(&self, vae: &WanVae, observation: &Observation) -> ModelResult<Tensor> {
        let layout = self.layout();
        let slots = layout.conditioning_frames;
        let latents = self.vae_encode(vae, observation, slots)?;
        let (_, _, t, h, w) = latents.dims5()?;
        if (t, h, w) != (slots, layout.latent_height, layout.latent_width) {
            return Err(ModelError::msg(format!(
                "cosmos: the VAE gave latents of {t}×{h}×{w}, the layout needs {slots}×{}×{}",
                layout.latent_height, layout.latent_width
            )));
        }
        Ok(latents)
    }

    /// Latent slots the VAE ψ encodes: the conditioning frames plus the action and
    /// future-proprio slots, whose latents of the blank frames are the "pre-injection latents".
    fn forecast_slots(&self) -> usize {
        let layout = self.layout();
        let mut n = layout.conditioning_frames;
        for f in [Some(layout.action_frame), layout.future_proprio_frame, layout.proprio_frame].into_iter().flatten() {
            n = n.max(f + 1);
        }
        n
    }

    /// The VAE ψ (module docs).
    fn vae_forecast(&self, vae: &WanVae, sample: &Tensor, current: &Observation) -> ModelResult<Option<Observation>> {
        let layout = self.layout();
        let (Some(fw), Some(fp)) = (layout.future_wrist_frame, layout.future_primary_frame) else {
            return Ok(None);
        };
        // off the O2A path: ψ runs while the actions execute
        let z = self.vae_encode(vae, current, self.forecast_slots())?;
        // spec §6 readout: pre-injection latents back on frames 0, 1, 4, 5; decode up to the
        // last future image slot (the VAE is causal, later frames do not matter)
        let keep = [Some(0), layout.proprio_frame, Some(layout.action_frame), layout.future_proprio_frame];
        let upto = fw.max(fp) + 1;
        let z_frames = z.dim(2)?;
        let frames = (0..upto)
            .map(|k| if keep.contains(&Some(k)) && k < z_frames { z.narrow(2, k, 1) } else { sample.narrow(2, k, 1) })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let video = vae.decode(&Tensor::cat(&frames, 2)?)?;
        let frame = |slot: usize| -> ModelResult<Tensor> { Ok(video.narrow(2, 4 * slot, 1)?.squeeze(2)?.squeeze(0)?) };
        let state = match layout.read_future_proprio(sample)? {
            Some(p) => p.squeeze(0)?,
            None => current.get("state")?.clone(),
        };
        Ok(Some(
            Observation::new(current.index + 1)
                .with("wrist", frame(fw)?)
                .with("primary", frame(fp)?)
                .with("state", state),
        ))
    }

    /// The DCT ψ (module docs).
    fn dct_forecast(
        &self,
        codec: &DctCodec,
        sample: &Tensor,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        let l = self.layout();
        let (Some(fw), Some(fq)) = (l.future_wrist_frame, l.future_primary_frame) else {
            return Ok(None);
        };
        let Some(proprio) = l.read_future_proprio(sample)? else {
            return Ok(None);
        };
        let device = sample.device().clone();
        let state: Vec<f32> =
            proprio.flatten_all()?.to_vec1::<f32>()?.into_iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let buf = sample.flatten_all()?.to_vec1::<f32>()?;
        let (wrist, primary) = (codec.frame(&buf, fw), codec.frame(&buf, fq));
        let image = |frame: &[f32]| codec.decode_image(frame).to_chw(&device).map_err(crate::error::model_err);
        let latents = codec.conditioning_latents(codec.conditioning(&state, &wrist, &primary), &device)?;
        let n = state.len();
        Ok(Some(
            Observation::new(current.index + 1)
                .with("latents", latents)
                .with("state", Tensor::from_vec(state, n, &device)?)
                .with("primary", image(&primary)?)
                .with("wrist", image(&wrist)?),
        ))
    }
}

impl WamModel for CosmosAdapter {
    type Condition = DenoiserCondition;
    type StepCtx = DenoiserContext;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, observation: &Observation) -> ModelResult<DenoiserCondition> {
        let text = self.text.as_ref().ok_or("cosmos: no instruction embedding bound")?;
        let latents = self.conditioning(observation)?;
        let clean = self.clean_latents(&latents, observation.get("state")?)?;
        Ok(self.denoiser.prepare(text, &clean, None)?)
    }

    fn solver(&self, _branch: usize, _track: usize, _cond: &DenoiserCondition) -> ModelResult<Box<dyn Solver>> {
        Ok(Box::new(self.replan_solver()?))
    }

    fn embed(
        &self,
        _branch: usize,
        input: &StepInput,
        cond: &DenoiserCondition,
    ) -> ModelResult<(Hidden, DenoiserContext)> {
        let track = &input.tracks[0];
        let noisy = NoisyLatent::new(track.latent.clone(), track.sigma)?;
        Ok(self.denoiser.embed(&noisy, cond)?)
    }

    fn blocks(
        &self,
        _branch: usize,
        h: Hidden,
        layers: Range<usize>,
        ctx: &DenoiserContext,
        cond: &DenoiserCondition,
    ) -> ModelResult<Hidden> {
        let dit = self.denoiser.dit();
        Ok(self.graphs.run(h, layers, &ctx.dit, cond.dit(), |h, l, s, c| dit.blocks(h, l, s, c))?)
    }

    fn output(
        &self,
        _branch: usize,
        h: Hidden,
        ctx: &DenoiserContext,
        _input: &StepInput,
        cond: &DenoiserCondition,
    ) -> ModelResult<Vec<Tensor>> {
        Ok(vec![self.denoiser.output(h, ctx, cond)?])
    }

    /// The action frame averaged over its repeats (spec §6), `[chunk, dim]`, un-normalized
    /// with the statistics.
    fn readout(&self, samples: &[BranchSample], _cond: &DenoiserCondition) -> ModelResult<Tensor> {
        let actions = self.layout().read_actions(&samples[0].tracks[0])?.squeeze(0)?;
        Ok(match &self.stats {
            Some(stats) => stats.actions().unnormalize(&actions)?,
            None => actions,
        })
    }

    fn forecast(
        &self,
        samples: &[BranchSample],
        _cond: &DenoiserCondition,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        let Some(encoder) = &self.encoder else { return Ok(None) };
        let sample = samples.first().ok_or("cosmos ψ: no final sample")?.tracks[0].to_dtype(DType::F32)?;
        match encoder {
            CosmosEncoder::Vae { vae, .. } => self.vae_forecast(vae, &sample, current),
            CosmosEncoder::Dct(codec) => self.dct_forecast(codec, &sample, current),
        }
    }

    fn action_track(&self) -> Option<(usize, usize)> {
        Some((0, 0))
    }

    /// The action frame's tiled chunk, averaged over its repeats (spec §6), `[chunk, dim]`.
    fn action_rows(&self, x0: &Tensor) -> ModelResult<Tensor> {
        let l = self.layout();
        Ok(l.read_actions(x0)?.reshape((l.action_chunk, l.action_dim))?)
    }

    /// The chunk tiled into the action frame (spec §6 injection).
    fn with_action_rows(&self, latent: &Tensor, rows: &Tensor) -> ModelResult<Tensor> {
        let l = self.layout();
        Ok(l.inject(latent, l.action_frame, &rows.reshape((1, l.action_chunk * l.action_dim))?)?)
    }

    /// The wrist and primary frames' tokens on their images' patch grid (one token per
    /// `patch_spatial` latent cells), the action frame's tokens as the queries.
    fn token_map(&self, _branch: usize) -> Option<TokenMap> {
        let cfg = self.denoiser.dit().config();
        let l = &cfg.layout;
        let (hp, wp) = (l.latent_height / cfg.patch_spatial, l.latent_width / cfg.patch_spatial);
        let frame_rows = |f: usize| (f * hp * wp..(f + 1) * hp * wp).collect::<Vec<_>>();
        let image = self.spec.observation.iter().find(|f| f.name == CAMERAS[0])?.shape.clone();
        if image.len() != 3 || image[1] % hp != 0 || image[2] % wp != 0 {
            return None;
        }
        let fields = [(CAMERAS[1], l.wrist_frame), (CAMERAS[0], l.primary_frame)]
            .into_iter()
            .filter_map(|(name, frame)| {
                Some(FieldTokens { field: name.into(), grid: (hp, wp), rows: frame_rows(frame?) })
            })
            .collect();
        Some(TokenMap { stream: Stream::Joint, fields, queries: frame_rows(l.action_frame) })
    }

    fn block_rows(
        &self,
        _branch: usize,
        h: Hidden,
        layer: usize,
        _stream: Stream,
        active: &Tensor,
        ctx: &DenoiserContext,
        cond: &DenoiserCondition,
    ) -> ModelResult<Hidden> {
        Ok(self.denoiser.dit().block_rows(layer, h, active, &ctx.dit, cond.dit())?)
    }

    fn attention_scores(
        &self,
        _branch: usize,
        h: &Hidden,
        layer: usize,
        _stream: Stream,
        queries: &[usize],
        ctx: &DenoiserContext,
        cond: &DenoiserCondition,
    ) -> ModelResult<Option<Vec<f32>>> {
        let rows: Vec<u32> = queries.iter().map(|&r| r as u32).collect();
        let rows = Tensor::new(rows.as_slice(), h.get(Stream::Joint)?.device())?;
        Ok(Some(self.denoiser.dit().attention_to(layer, h, &rows, &ctx.dit, cond.dit())?.to_vec1::<f32>()?))
    }

    /// Profile §5: the state in [−1, 1] (scale 1), images in 0..255 (scale 255); at latent
    /// level every field as it is.
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        let Some(encoder) = &self.encoder else {
            return score_every_field(predicted, real);
        };
        let mut out = vec![ScoreInput {
            name: "state".into(),
            predicted: predicted.get("state")?.to_dtype(DType::F32)?,
            real: real.get("state")?.to_dtype(DType::F32)?,
            delta: None,
        }];
        for camera in CAMERAS {
            out.push(ScoreInput {
                name: camera.into(),
                predicted: encoder.pixels(predicted.get(camera)?)?,
                real: encoder.pixels(real.get(camera)?)?,
                delta: None,
            });
        }
        Ok(out)
    }
}

impl Adapter for CosmosAdapter {
    fn inputs(&self) -> &RawInputs {
        &self.inputs
    }

    /// The task string as it is (the shipped T5 embeddings are keyed by it).
    fn prompt(&self, instruction: &str) -> String {
        instruction.to_string()
    }

    fn with_instruction(&self, _prompt: &str, text: &Tensor) -> Result<Self> {
        Ok(Self { text: Some(text.clone()), ..self.clone() })
    }

    fn preprocess(&self, raw: &RawObservation, index: u64) -> Result<Observation> {
        let encoder = self.encoder.as_ref().ok_or_else(|| {
            PolicyError::Usage("cosmos: a latent-level adapter takes model-input observations".into())
        })?;
        let device = &self.spec.device;
        let layout = self.layout();
        let mut obs = Observation::new(index);
        for camera in CAMERAS {
            let image = encoder.preprocess(raw.camera(camera, &CAMERAS)?)?;
            obs.insert(camera, image.to_chw(device)?);
        }
        check_state(&raw.state, layout.proprio_dim)?;
        let state = match &self.stats {
            Some(stats) => stats.normalize_proprio(&raw.state),
            None => raw.state.iter().map(|v| *v as f32).collect(),
        };
        obs.insert("state", Tensor::from_vec(state, layout.proprio_dim, device)?);
        Ok(obs)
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
    fn blank_prefix_ends_at_the_first_camera_slot() {
        let mut layout = Layout::libero();
        assert_eq!(first_camera_slot(&layout, 4), Some(2));
        assert_eq!(first_camera_slot(&layout, 3), Some(2));
        assert_eq!(first_camera_slot(&layout, 2), None);
        // no proprio slot before the cameras: the prefix is frame 0 alone
        (layout.proprio_frame, layout.wrist_frame, layout.primary_frame) = (None, Some(1), Some(2));
        assert_eq!(first_camera_slot(&layout, 4), Some(1));
        (layout.wrist_frame, layout.primary_frame) = (None, None);
        assert_eq!(first_camera_slot(&layout, 4), None);
    }

    /// The conditioning latents (and ψ's 6-slot encode) from the cached blank prefix plus the
    /// resumed camera frames equal the plain encode of the whole video, on every observation;
    /// the prefix is encoded once and shared by the adapter's clones.
    #[test]
    fn vae_latents_after_the_cached_prefix_equal_the_plain_encode() {
        use crate::build::{self, BuildOptions, Size};
        use wamachine_core::golden::compare;
        let built = build::cosmos(&BuildOptions::cpu(Size::Small, 5)).unwrap();
        let adapter = built.policy.adapter().clone();
        let Some(CosmosEncoder::Vae { vae, preprocess }) = adapter.encoder() else { panic!("a VAE encoder") };
        let s = preprocess.size;
        let image = |seed| wamachine_solver::SeededNoise::new(seed).standard_normal(&[3, s, s], &Device::Cpu).unwrap();
        let fork = adapter.clone();
        for (step, model) in [(0, &adapter), (1, &fork), (2, &adapter)] {
            let obs = Observation::new(step)
                .with("primary", image(2 * step).tanh().unwrap())
                .with("wrist", image(2 * step + 1).tanh().unwrap());
            let (conditioning, forecast) = (model.layout().conditioning_frames, model.forecast_slots());
            for (slots, cached) in [
                (conditioning, model.conditioning(&obs).unwrap()),
                (forecast, model.vae_encode(vae, &obs, forecast).unwrap()),
            ] {
                let plain = vae.encode(&model.video(&obs, 0..slots).unwrap()).unwrap();
                assert_eq!(cached.dims(), &[1, 16, slots, 4, 4]);
                let (max_abs, rel) = compare(&cached, &plain).unwrap();
                println!("observation {step}, {slots} slots: max_abs {max_abs:.2e}, rel {rel:.2e}");
                assert!(rel <= 1e-6, "observation {step}, {slots} slots: rel {rel:.3e}");
            }
        }
        let entries = adapter.blank_prefix.entries.lock().unwrap();
        assert_eq!(entries.len(), 1, "one prefix (2 slots, 32×32, CPU) for both encodes and both clones");
        assert_eq!((entries[0].0.slots, entries[0].1.state.frames()), (2, 5));
    }

    #[test]
    fn full_size_geometry() {
        // 224 / 8 = 28 latents (spec §6), the small one 32 / 8 = 4; a mismatch is named
        let v = wamachine_vae::Config::wan21();
        check_geometry(&Preprocess::libero(), &v, &Layout::libero()).unwrap();
        let small = crate::build::cosmos_config(crate::build::Size::Small);
        check_geometry(&Preprocess::new((40, 40), 32), &v, &small.layout).unwrap();
        let e = check_geometry(&Preprocess::new((256, 256), 256), &v, &Layout::libero()).unwrap_err().to_string();
        assert!(e.contains("32×32 latents") && e.contains("28×28"), "{e}");
    }
}
