//! Fast-WAM-IDM's adapter ([`FastWamAdapter`]) on LIBERO: cameras + proprio → model inputs →
//! actions (spec `fast-wam-idm.md` §6.1, §6.2, §6.4, §7.2), two branches run one after the
//! other exactly as the native [`wamachine_fastwam::idm::replan`]:
//!
//! - branch 0 `video`: the video DiT, one `Video` stream, track `video` `[1, C, T, H, W]` (time
//!   axis 2), shifted flow Euler with the frame-0 reset to the observation latent;
//! - branch 1 `action`: the action DiT, one `Action` stream, track `action` `[1, S_a, A]` (time
//!   axis 1); its condition needs the final video latent, so `prepare_branch` runs the t = 0
//!   prefill (counted as `video.num_layers` layer evaluations).
//!
//! **Images** (cameras `primary` = `agentview_image`, `wrist` = `robot0_eye_in_hand_image`,
//! rendered 256×256): rotated 180°, center-crop-resized to 224×224 (antialiased bilinear; a
//! plain resize for square renders), scaled `x·2/255 − 1`, concatenated side by side
//! `[primary | wrist]` → 224×448 and VAE-encoded as a 1-frame video → the first-frame latent.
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
//! **ψ (OR prediction)**: the final video latent VAE-decoded (1 + 4(F − 1) frames; only the
//! latents up to the chosen frame's are decoded, the decoder being causal); decoded
//! frame i is control step `4·i` after the observation, the next observation comes after
//! `replan_steps` executed actions (10 of 32): the frame nearest `replan_steps / 4` (step 10
//! lies halfway between frames 2 and 3 — ties go to the **later** frame, the first one at or
//! after the next observation; CONVENTIONS "OR predicted frame"), split back into the primary
//! and wrist halves. Fast-WAM predicts no proprio: the predicted state is the current one (the
//! profile scores the two images only, in [−1, 1]).
//!
//! **DCT** ([`FastWamCode::Dct`], the models trained on the reacher task, `crates/sim`): the
//! camera frames in [0, 1] as rendered (resized to the code's size), each block-DCT coded
//! ([`crate::dct`]) and laid side by side `[primary | wrist]` along the latent width (the code of
//! their concatenation); one latent frame per video frame (no temporal compression), so ψ is
//! latent frame `i` of the final video as it is, its two halves decoded to the predicted images
//! (and kept as the predicted `latent`); the OR score reads the images mapped to [−1, 1].
//!
//! **Latent level** (no encoder, [`FastWamAdapter::new`]): observations carry `latent`
//! `[1, C, 1, H, W]`, `state` and `primary` / `wrist` images compared as they are by the OR
//! score.

use std::ops::Range;
use std::sync::Arc;

use candle_core::{DType, Tensor};
use wamachine_core::segments::SegmentGraphs;
use wamachine_core::{Hidden, SplitDit, Stream};
use wamachine_fastwam::postprocess::{executable_actions, MinMax};
use wamachine_fastwam::{idm, ActionCondition, ActionStep, FastWam, PrefillCache, StepInput as DitInput};
use wamachine_fastwam::{VideoCondition, VideoStep};
use wamachine_solver::{SchedulePrecision, Solver};
use wamachine_stateful::{
    score_every_field, BranchSample, BranchSpec, FieldSpec, FieldTokens, ModelError, ModelResult, ModelSpec,
    Observation, ScoreInput, StepInput, TokenMap, TrackSpec, WamModel,
};
use wamachine_vae::WanVae;

use crate::adapter::{Adapter, Camera, RawInputs};
use crate::dct::DctImageCode;
use crate::error::{PolicyError, Result};
use crate::image::Image;
use crate::observation::RawObservation;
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

/// The decoded frame ψ uses out of `frames` when the next observation comes after
/// `replan_steps` actions and a decoded frame spans `ratio` control steps: the nearest to
/// `replan_steps / ratio`, ties to the later frame.
pub fn predicted_frame(replan_steps: usize, ratio: usize, frames: usize) -> usize {
    // round half up of replan_steps / ratio in integers
    ((2 * replan_steps + ratio) / (2 * ratio)).min(frames.saturating_sub(1))
}

/// Latent frames a causal decode needs for pixel frame `i` when each latent after the first
/// decodes to `stride` frames: latent 0 gives frame 0, latent j ≥ 1 frames `stride·(j−1)+1 ..= stride·j`.
pub fn latents_for_frame(i: usize, stride: usize) -> usize {
    1 + i.div_ceil(stride)
}

/// Two DCT-coded cameras side by side must be the DiT's latent grid and channels.
pub fn check_dct_geometry(code: &DctImageCode, cfg: &wamachine_fastwam::Config) -> Result<()> {
    let (side, s) = (code.latent_side(), &cfg.sizes);
    if (side, 2 * side, code.channels()) != (s.latent_height, s.latent_width, cfg.video.in_dim) {
        return Err(PolicyError::Usage(format!(
            "fastwam: two DCT-coded {0}² cameras side by side give {1} × {side} × {2} latents, the DiT expects {3} × {4} × {5}",
            code.image_size(),
            code.channels(),
            2 * side,
            cfg.video.in_dim,
            s.latent_height,
            s.latent_width
        )));
    }
    Ok(())
}

/// How camera frames become the first-frame latent and the final video becomes ψ's frames.
#[derive(Clone)]
pub enum FastWamCode {
    /// The Wan2.2 VAE with LIBERO preprocessing.
    Vae { vae: Arc<WanVae>, preprocess: Preprocess },
    /// The block-DCT code of each camera frame (frames in [0, 1]), side by side (module docs).
    Dct(Arc<DctImageCode>),
}

impl FastWamCode {
    /// The model image size (H, W) of one camera.
    fn size(&self) -> (usize, usize) {
        match self {
            FastWamCode::Vae { preprocess, .. } => preprocess.size,
            FastWamCode::Dct(code) => (code.image_size(), code.image_size()),
        }
    }

    /// Pixel frames per latent frame after the first (the VAE's 4; 1 for the DCT).
    fn temporal_stride(&self) -> usize {
        match self {
            FastWamCode::Vae { vae, .. } => vae.config().temporal_stride(),
            FastWamCode::Dct(_) => 1,
        }
    }

    /// A model image `[3, h, w]` in [−1, 1] (the OR score's image space).
    fn signed_pixels(&self, t: &Tensor) -> ModelResult<Tensor> {
        let t = t.to_dtype(DType::F32)?;
        Ok(match self {
            FastWamCode::Vae { .. } => t,
            FastWamCode::Dct(_) => t.affine(2.0, -1.0)?,
        })
    }
}

/// The image code and ψ's frame choice of the pixel road.
#[derive(Clone)]
pub struct FastWamEncoder {
    pub code: FastWamCode,
    /// Actions executed per replan (10 of 32), for ψ's frame choice.
    pub replan_steps: usize,
    /// Control steps per decoded video frame (`action_video_freq_ratio` 4).
    pub video_ratio: usize,
}

/// The dataset statistics of proprio and actions.
#[derive(Clone, Debug)]
struct Stats {
    proprio: MinMax,
    actions: MinMax,
}

/// The condition of one replan: the context `[text ; proprio]`, the video condition, the
/// observation latent, and — after the prefill — the action condition.
pub struct FastWamCondition {
    context: Tensor,
    video: VideoCondition,
    first_frame: Tensor,
    action: Option<ActionCondition>,
}

impl FastWamCondition {
    pub fn video(&self) -> &VideoCondition {
        &self.video
    }

    /// The action condition, once the prefill has run.
    pub fn action(&self) -> Option<&ActionCondition> {
        self.action.as_ref()
    }
}

/// The per-forward context of either branch.
pub enum FastWamStep {
    Video(VideoStep),
    Action(ActionStep),
}

/// Fast-WAM-IDM as a [`WamModel`] (module docs).
#[derive(Clone)]
pub struct FastWamAdapter {
    model: FastWam,
    encoder: Option<FastWamEncoder>,
    text: Option<Tensor>,
    /// Put in front of the instruction to make the prompt ([`PROMPT`] by default).
    prompt_prefix: String,
    stats: Option<Stats>,
    precision: SchedulePrecision,
    spec: ModelSpec,
    inputs: RawInputs,
    video_graphs: SegmentGraphs<VideoStep, VideoCondition>,
    action_graphs: SegmentGraphs<ActionStep, ActionCondition>,
}

impl FastWamAdapter {
    /// The latent-level adapter (module docs); `image` the `[3, h, w]` size of each camera image
    /// the OR score compares.
    pub fn new(model: FastWam, image: [usize; 3]) -> Self {
        let cfg = model.config().clone();
        let s = &cfg.sizes;
        let spec = ModelSpec {
            id: "fastwam".into(),
            branches: vec![
                BranchSpec {
                    name: "video".into(),
                    streams: vec![Stream::Video],
                    num_layers: cfg.video.num_layers,
                    num_stages: cfg.sampler.num_inference_steps,
                    tracks: vec![TrackSpec::new(
                        "video",
                        [1, cfg.video.in_dim, s.latent_frames, s.latent_height, s.latent_width],
                        2,
                    )],
                    prepare_layers: 0,
                },
                BranchSpec {
                    name: "action".into(),
                    streams: vec![Stream::Action],
                    num_layers: cfg.action.num_layers,
                    num_stages: cfg.sampler.num_inference_steps,
                    tracks: vec![TrackSpec::new("action", [1, s.action_horizon, cfg.action.action_dim], 1)],
                    // the t = 0 video prefill of every layer's K/V
                    prepare_layers: cfg.video.num_layers,
                },
            ],
            observation: vec![
                FieldSpec::new("latent", [1, cfg.video.in_dim, 1, s.latent_height, s.latent_width]),
                FieldSpec::new("state", [cfg.proprio_dim]),
                FieldSpec::new("primary", image),
                FieldSpec::new("wrist", image),
            ],
            device: model.device().clone(),
        };
        let inputs = RawInputs { cameras: Vec::new(), state_dim: cfg.proprio_dim, frame_max: 255.0 };
        Self {
            model,
            encoder: None,
            text: None,
            prompt_prefix: PROMPT.to_string(),
            stats: None,
            precision: SchedulePrecision::F32,
            spec,
            inputs,
            video_graphs: SegmentGraphs::new(false, &candle_core::Device::Cpu),
            action_graphs: SegmentGraphs::new(false, &candle_core::Device::Cpu),
        }
    }

    /// The pixel road: the cameras through `encoder` (geometry checked against the latent grid).
    pub fn with_encoder(mut self, encoder: FastWamEncoder) -> Result<Self> {
        let cfg = self.model.config();
        let raw = match &encoder.code {
            FastWamCode::Vae { vae, preprocess } => {
                check_geometry(preprocess, vae.config(), &cfg.sizes)?;
                preprocess.raw
            }
            FastWamCode::Dct(code) => {
                check_dct_geometry(code, cfg)?;
                self.inputs.frame_max = 1.0;
                (code.image_size(), code.image_size())
            }
        };
        let (h, w) = encoder.code.size();
        self.spec.observation = vec![
            FieldSpec::new("primary", [3, h, w]),
            FieldSpec::new("wrist", [3, h, w]),
            FieldSpec::new("state", [cfg.proprio_dim]),
        ];
        self.inputs.cameras = CAMERAS.iter().map(|name| Camera { name: name.to_string(), size: raw }).collect();
        self.encoder = Some(encoder);
        Ok(self)
    }

    /// Normalizes the proprio and post-processes chunks into executable actions (denormalised,
    /// gripper binarised) with the dataset statistics.
    pub fn with_stats(mut self, stats: &DatasetStats) -> Result<Self> {
        let cfg = self.model.config();
        let proprio = stats.range(&["proprio"], cfg.proprio_dim)?;
        let actions = stats.range(&["action", "actions"], cfg.action.action_dim)?;
        self.stats = Some(Stats {
            proprio: MinMax::new(&proprio.min, &proprio.max)?,
            actions: MinMax::new(&actions.min, &actions.max)?,
        });
        Ok(self)
    }

    /// Prompts are `prefix + instruction` (the LIBERO template by default; `""`: the
    /// instruction as it is, for instruction encoders keyed by it).
    pub fn with_prompt_prefix(mut self, prefix: &str) -> Self {
        self.prompt_prefix = prefix.to_string();
        self
    }

    /// `[1, L_t, text_dim]`: the umT5 embedding of the episode's prompt (padded rows zeroed).
    pub fn with_text(mut self, text: Tensor) -> Self {
        self.text = Some(text);
        self
    }

    /// On a CUDA device, runs every block segment of both experts as a CUDA graph, captured at
    /// its first call ([`wamachine_core::graphs`]): the action expert's 32 tokens make eager
    /// launches host-bound. A no-op on the CPU and in builds without the `cuda` feature.
    pub fn with_cuda_graphs(mut self, on: bool) -> Self {
        self.video_graphs = SegmentGraphs::new(on, &self.spec.device);
        self.action_graphs = SegmentGraphs::new(on, &self.spec.device);
        self
    }

    /// Whether the block segments run as CUDA graphs.
    pub fn cuda_graphs(&self) -> bool {
        self.video_graphs.is_on()
    }

    /// The schedule's rounding (`Bf16Inputs` for the official bf16 eval).
    pub fn with_precision(mut self, precision: SchedulePrecision) -> Self {
        self.precision = precision;
        self
    }

    pub fn model(&self) -> &FastWam {
        &self.model
    }

    pub fn precision(&self) -> SchedulePrecision {
        self.precision
    }

    /// The prefill of the final video latent (spec §4.4); its blocks replayed as a CUDA graph
    /// with the video steps' buffers when graphs are on.
    fn prefill(&self, latent: &Tensor, cond: &VideoCondition) -> ModelResult<PrefillCache> {
        #[cfg(feature = "cuda")]
        if let Some(g) = self.video_graphs.graphs() {
            return Ok(self.model.video().prefill_graphed(g, latent, cond)?);
        }
        Ok(self.model.prefill(latent, cond)?)
    }

    /// `ctx = [text ; proprio_encoder(state)]` of an observation.
    pub fn context(&self, observation: &Observation) -> ModelResult<Tensor> {
        let text = self.text.as_ref().ok_or("fastwam: no instruction embedding bound")?;
        let state = observation.get("state")?;
        let proprio = self.model.config().proprio_dim;
        Ok(self.model.context(text, &state.to_dtype(DType::F32)?.reshape((1, proprio))?)?)
    }

    /// The first-frame latent: the observation's `latent`, or the VAE code of its cameras.
    fn first_frame(&self, observation: &Observation) -> ModelResult<Tensor> {
        if let Ok(latent) = observation.get("latent") {
            return Ok(latent.clone());
        }
        let encoder = self.encoder.as_ref().ok_or("fastwam: a latent-level adapter needs `latent`")?;
        let s = &self.model.config().sizes;
        let latent = match &encoder.code {
            FastWamCode::Vae { vae, .. } => {
                let image = Tensor::cat(&[observation.get("primary")?, observation.get("wrist")?], 2)?;
                vae.encode(&image.unsqueeze(1)?.unsqueeze(0)?)?
            }
            FastWamCode::Dct(code) => code.observation_latent(observation)?,
        };
        let (_, _, t, h, w) = latent.dims5()?;
        if (t, h, w) != (1, s.latent_height, s.latent_width) {
            return Err(ModelError::msg(format!(
                "fastwam: the VAE gave a {t}×{h}×{w} latent, the DiT expects 1×{}×{}",
                s.latent_height, s.latent_width
            )));
        }
        Ok(latent)
    }
}

impl WamModel for FastWamAdapter {
    type Condition = FastWamCondition;
    type StepCtx = FastWamStep;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, observation: &Observation) -> ModelResult<FastWamCondition> {
        let s = &self.model.config().sizes;
        let context = self.context(observation)?;
        let video = self.model.video_condition(&context, (s.latent_frames, s.latent_height, s.latent_width))?;
        let first_frame = self.first_frame(observation)?;
        Ok(FastWamCondition { context, video, first_frame, action: None })
    }

    fn solver(&self, branch: usize, _track: usize, cond: &FastWamCondition) -> ModelResult<Box<dyn Solver>> {
        let cfg = self.model.config();
        Ok(if branch == 0 {
            Box::new(idm::video_solver(cfg, &cond.first_frame, self.precision)?.with_finite_check(false))
        } else {
            Box::new(idm::action_solver(cfg, self.precision)?.with_finite_check(false))
        })
    }

    /// The action branch's prefill of the final video latent (spec §4.4). Replaces any earlier
    /// one of the same condition.
    fn prepare_branch(&self, branch: usize, cond: &mut FastWamCondition, earlier: &[BranchSample]) -> ModelResult<()> {
        if branch == 1 {
            let video = earlier.first().ok_or("the action branch needs the final video latent")?;
            let prefill = self.prefill(&video.tracks[0], &cond.video)?;
            cond.action = Some(self.model.action_condition(&cond.context, prefill)?);
        }
        Ok(())
    }

    fn embed(&self, branch: usize, input: &StepInput, cond: &FastWamCondition) -> ModelResult<(Hidden, FastWamStep)> {
        let track = &input.tracks[0];
        let dit_input = DitInput { latent: track.latent.clone(), t: track.time };
        if branch == 0 {
            let (h, step) = self.model.video().embed(&dit_input, &cond.video)?;
            Ok((h, FastWamStep::Video(step)))
        } else {
            let action = cond.action.as_ref().ok_or("the action branch ran before its prefill")?;
            let (h, step) = self.model.action().embed(&dit_input, action)?;
            Ok((h, FastWamStep::Action(step)))
        }
    }

    fn blocks(
        &self,
        _branch: usize,
        h: Hidden,
        layers: Range<usize>,
        ctx: &FastWamStep,
        cond: &FastWamCondition,
    ) -> ModelResult<Hidden> {
        let (video, action) = (self.model.video(), self.model.action());
        match ctx {
            FastWamStep::Video(step) => {
                Ok(self.video_graphs.run(h, layers, step, &cond.video, |h, l, s, c| video.blocks(h, l, s, c))?)
            }
            FastWamStep::Action(step) => {
                let cond = cond.action.as_ref().ok_or("the action branch ran before its prefill")?;
                Ok(self.action_graphs.run(h, layers, step, cond, |h, l, s, c| action.blocks(h, l, s, c))?)
            }
        }
    }

    fn output(
        &self,
        _branch: usize,
        h: Hidden,
        ctx: &FastWamStep,
        _input: &StepInput,
        cond: &FastWamCondition,
    ) -> ModelResult<Vec<Tensor>> {
        let v = match ctx {
            FastWamStep::Video(step) => self.model.video().output(h, step, &cond.video)?,
            FastWamStep::Action(step) => {
                let action = cond.action.as_ref().ok_or("the action branch ran before its prefill")?;
                self.model.action().output(h, step, action)?
            }
        };
        Ok(vec![v])
    }

    /// The action chunk `[S_a, A]`: normalised units, or executable actions with statistics.
    fn readout(&self, samples: &[BranchSample], _cond: &FastWamCondition) -> ModelResult<Tensor> {
        let chunk = samples.get(1).ok_or("no action sample")?.tracks[0].squeeze(0)?.to_dtype(DType::F32)?;
        match &self.stats {
            None => Ok(chunk),
            Some(stats) => {
                let rows = executable_actions(&chunk, &stats.actions)?;
                let (n, a) = (rows.len(), rows.first().map_or(0, Vec::len));
                let flat: Vec<f32> = rows.into_iter().flatten().map(|v| v as f32).collect();
                Tensor::from_vec(flat, (n, a), chunk.device()).map_err(ModelError::from)
            }
        }
    }

    fn action_track(&self) -> Option<(usize, usize)> {
        Some((1, 0))
    }

    /// The video branch's observation tokens: latent frame 0 holds `[primary | wrist]` side by
    /// side, so each camera owns half of its token columns; the future frames' tokens query.
    fn token_map(&self, branch: usize) -> Option<TokenMap> {
        let cfg = self.model.config();
        let s = &cfg.sizes;
        let [_, ph, pw] = cfg.video.patch_size;
        let (hp, wp) = (s.latent_height / ph, s.latent_width / pw);
        let image = self.spec.observation.iter().find(|f| f.name == "primary")?.shape.clone();
        if branch != 0 || wp % 2 != 0 || image.len() != 3 || image[1] % hp != 0 || image[2] % (wp / 2) != 0 {
            return None;
        }
        let half = wp / 2;
        let rows = |offset: usize| (0..hp).flat_map(|i| (0..half).map(move |j| i * wp + offset + j)).collect();
        let fields = vec![
            FieldTokens { field: "primary".into(), grid: (hp, half), rows: rows(0) },
            FieldTokens { field: "wrist".into(), grid: (hp, half), rows: rows(half) },
        ];
        Some(TokenMap { stream: Stream::Video, fields, queries: (hp * wp..s.latent_frames * hp * wp).collect() })
    }

    fn forecast(
        &self,
        samples: &[BranchSample],
        _cond: &FastWamCondition,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        let Some(encoder) = &self.encoder else { return Ok(None) };
        let video = samples.first().ok_or("no video sample")?.tracks[0].to_dtype(DType::F32)?;
        let stride = encoder.code.temporal_stride();
        let latents = video.dim(2)?;
        let i = predicted_frame(encoder.replan_steps, encoder.video_ratio, 1 + stride * latents.saturating_sub(1));
        let vae = match &encoder.code {
            FastWamCode::Vae { vae, .. } => vae,
            FastWamCode::Dct(code) => return Ok(Some(code.forecast(&video.narrow(2, i, 1)?, current)?)),
        };
        // the decoder is causal: frame i needs only the latents up to the one it comes from
        let decoded = vae.decode(&video.narrow(2, 0, latents_for_frame(i, stride))?)?;
        let frame = decoded.narrow(2, i, 1)?.squeeze(2)?.squeeze(0)?;
        let w = encoder.code.size().1;
        Ok(Some(
            Observation::new(current.index + 1)
                .with("primary", frame.narrow(2, 0, w)?.contiguous()?)
                .with("wrist", frame.narrow(2, w, w)?.contiguous()?)
                .with("state", current.get("state")?.clone()),
        ))
    }

    /// Profile §5: primary and wrist RGB in [−1, 1] (weights = pixel counts in the profile); at
    /// latent level every field as it is.
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        let Some(encoder) = &self.encoder else {
            return score_every_field(predicted, real);
        };
        CAMERAS
            .iter()
            .map(|c| {
                Ok(ScoreInput {
                    name: c.to_string(),
                    predicted: encoder.code.signed_pixels(predicted.get(c)?)?,
                    real: encoder.code.signed_pixels(real.get(c)?)?,
                    delta: None,
                })
            })
            .collect()
    }
}

impl Adapter for FastWamAdapter {
    fn inputs(&self) -> &RawInputs {
        &self.inputs
    }

    fn prompt(&self, instruction: &str) -> String {
        format!("{}{instruction}", self.prompt_prefix)
    }

    fn with_instruction(&self, _prompt: &str, text: &Tensor) -> Result<Self> {
        Ok(Self { text: Some(text.clone()), ..self.clone() })
    }

    fn preprocess(&self, raw: &RawObservation, index: u64) -> Result<Observation> {
        let encoder = self.encoder.as_ref().ok_or_else(|| {
            PolicyError::Usage("fastwam: a latent-level adapter takes model-input observations".into())
        })?;
        let device = &self.spec.device;
        let mut obs = Observation::new(index);
        for camera in CAMERAS {
            let raw = raw.camera(camera, &CAMERAS)?;
            let image = match &encoder.code {
                FastWamCode::Vae { preprocess, .. } => preprocess.image(raw)?,
                FastWamCode::Dct(code) => raw.resize(code.image_size(), code.image_size())?,
            };
            obs.insert(camera, image.to_chw(device)?);
        }
        let dims = self.model.config().proprio_dim;
        check_state(&raw.state, dims)?;
        let state: Vec<f32> = match &self.stats {
            Some(stats) => stats.proprio.normalize_proprio(&raw.state).into_iter().map(|v| v as f32).collect(),
            None => raw.state.iter().map(|v| *v as f32).collect(),
        };
        obs.insert("state", Tensor::from_vec(state, dims, device)?);
        Ok(obs)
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
        // small (2 of 8 actions): 0.5 → frame 1; never past the last frame
        assert_eq!(predicted_frame(2, 4, 9), 1);
        assert_eq!(predicted_frame(100, 4, 9), 8);
    }

    #[test]
    fn latents_a_frame_needs() {
        // frame 0 from latent 0; frames 1..=4 from latent 1; frame 5 from latent 2
        let needed: Vec<usize> = (0..=8).map(|i| latents_for_frame(i, 4)).collect();
        assert_eq!(needed, [1, 2, 2, 2, 2, 3, 3, 3, 3]);
        // LIBERO's ψ frame 3 of 9: two of the three latents
        assert_eq!(latents_for_frame(predicted_frame(10, 4, 9), 4), 2);
    }

    #[test]
    fn full_size_geometry() {
        // 224 × 448 / 16 = 14 × 28 latents (spec §6.3)
        let v = wamachine_vae::Config::wan22();
        check_geometry(&Preprocess::libero(), &v, &wamachine_fastwam::config::Config::libero().sizes).unwrap();
        let small = crate::build::fastwam_config(crate::build::Size::Small);
        check_geometry(&Preprocess { raw: (72, 72), size: (64, 64) }, &v, &small.sizes).unwrap();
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
