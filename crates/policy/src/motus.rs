//! Motus's adapter ([`MotusAdapter`]) on RoboTwin 2.0: cameras + joint state → model inputs →
//! actions (spec `motus.md` §3, §4.4, §7). One joint branch (the coupled layer groups), a hidden
//! state of three streams (video, action, und — Residual Rescaling gives each its own α and gate)
//! and two tracks advanced by every joint call, exactly as the native
//! [`wamachine_motus::MotusSolver`]: `video` `[1, C, F, H, W]` (time axis 2, flow Euler with the
//! frame-0 reset to the observation latent) and `action` `[1, N, A]` (time axis 1).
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
//! not de-normalized (§7 step 7). Optional statistics supply the per-dimension action range that
//! the OR state component divides by (`action`/`actions` min/max; profile §5).
//!
//! **Text / VLM**: prompt = the fixed scene prefix + the instruction; umT5 once per instruction
//! (zero-padded to `text_len`, then `text_embedding` and every group's cross-attention K/V once
//! per instruction inside [`Motus::text_context`]); Qwen3-VL once per replan on (prompt, image).
//!
//! **ψ (OR prediction)**: the **last** decoded future frame of the final video latent (profile
//! `predicted_frame = "last"`), mapped back to [0, 1], and the final action of the chunk as the
//! predicted state (absolute joint targets).
//!
//! **DCT** ([`MotusCode::Dct`], the models trained on the reacher task, `crates/sim`): the camera
//! frames `primary` and `wrist` in [0, 1] as rendered (resized to the code's size), block-DCT
//! coded side by side `[primary | wrist]` (the reacher's composite, [`crate::dct`]) → `c0`; the
//! VLM features come from a frozen projection of the instruction's text embedding and of `c0`
//! ([`LatentVlm`]). ψ: the latent frame nearest the next observation
//! ([`crate::fastwam::predicted_frame`]: Motus's "last" frame is the next observation on RoboTwin,
//! where all 16 actions execute; the reacher executes fewer), its halves decoded; the OR score
//! reads `image`, the two predicted images side by side `[3, S, 2S]` in [0, 1] against the real
//! ones. The reacher's actions are velocity commands, so the chunk predicts no next state (the
//! predicted state is the current one and is not scored).
//!
//! **Latent level** (no encoders, [`MotusAdapter::new`]): observations carry `latent`
//! `[1, C, 1, H, W]` (`c0`), `state`, `vlm` `[1, L_u, vlm_dim]` (the VLM's last hidden state)
//! and `image` (compared as it is by the OR score).

use std::ops::Range;
use std::sync::Arc;

use candle_core::{DType, Tensor};
use wamachine_core::segments::SegmentGraphs;
use wamachine_core::{Hidden, SplitDit, Stream};
use wamachine_motus::{Condition, Frame0Reset, Motus, MotusInput, StepContext, TextContext, VlmFeatures};
use wamachine_qwen3vl::{Processor, Qwen3VL, RgbImage};
use wamachine_solver::{FlowConfig, FlowEuler, Solver};
use wamachine_stateful::{
    BranchSample, BranchSpec, FieldSpec, FieldTokens, ModelError, ModelResult, ModelSpec, Observation, ScoreInput,
    StepInput, TokenMap, TrackSpec, WamModel,
};
use wamachine_vae::WanVae;

use crate::adapter::{Adapter, Camera, RawInputs};
use crate::dct::{DctImageCode, ROW_CAMERAS};
use crate::error::{model_err, PolicyError, Result};
use crate::fastwam::predicted_frame;
use crate::image::Image;
use crate::latent_vlm::LatentVlm;
use crate::observation::RawObservation;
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

/// The VAE, the VLM with its processor, and the preprocessing of the pixel road.
#[derive(Clone)]
pub struct MotusEncoders {
    pub vae: Arc<WanVae>,
    pub vlm: Arc<Qwen3VL>,
    pub processor: Arc<Processor>,
    pub preprocess: Preprocess,
}

impl MotusEncoders {
    /// The VLM's last hidden state for (prompt, image `[3, H, W]` in [0, 1]).
    pub fn vlm_features(&self, prompt: &str, image: &Tensor) -> ModelResult<Tensor> {
        let (_, h, w) = image.dims3()?;
        let hwc = image.permute((1, 2, 0))?.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let rgb = RgbImage::from_unit_float(h, w, &hwc).map_err(model_err)?;
        let inputs = self.processor.motus_prompt(prompt, &rgb, image.device()).map_err(model_err)?;
        Ok(self.vlm.forward(&inputs)?)
    }
}

/// The block-DCT road of the reacher models (module docs).
#[derive(Clone)]
pub struct MotusDct {
    pub code: Arc<DctImageCode>,
    /// What stands in for Qwen3-VL.
    pub vlm: Arc<LatentVlm>,
    /// Actions executed per replan, for ψ's frame choice.
    pub replan_steps: usize,
    /// Control steps per latent frame.
    pub video_ratio: usize,
}

/// How camera frames become `c0` and the VLM features, and the final video ψ's frames.
#[derive(Clone)]
pub enum MotusCode {
    /// The Wan2.2 VAE and Qwen3-VL with RoboTwin preprocessing.
    Encoders(MotusEncoders),
    /// The block-DCT code of the reacher's cameras and a frozen projection standing in for
    /// the VLM.
    Dct(MotusDct),
}

/// The bound instruction: its prompt, its text embedding and the text context built from it.
#[derive(Clone)]
struct Instruction {
    prompt: String,
    embedding: Tensor,
    context: Arc<TextContext>,
}

/// Motus as a [`WamModel`] (module docs).
#[derive(Clone)]
pub struct MotusAdapter {
    model: Motus,
    code: Option<MotusCode>,
    instruction: Option<Instruction>,
    /// Put in front of the instruction to make the prompt ([`SCENE_PREFIX`] by default).
    prompt_prefix: String,
    flow: FlowConfig,
    latent_frames: usize,
    action_range: Option<Tensor>,
    spec: ModelSpec,
    inputs: RawInputs,
    graphs: SegmentGraphs<StepContext, Condition>,
}

impl MotusAdapter {
    /// The latent-level adapter (module docs): `video` the latent size `(F, H, W)` (RoboTwin:
    /// 3 × 24 × 20), `vlm_tokens` L_u of the VLM prompt, `image` the `[3, h, w]` size of the
    /// image the OR score compares.
    pub fn new(model: Motus, video: (usize, usize, usize), vlm_tokens: usize, image: [usize; 3]) -> Self {
        let cfg = model.config().clone();
        let (f, h, w) = video;
        let c = cfg.video.in_dim;
        let spec = ModelSpec {
            id: "motus".into(),
            branches: vec![BranchSpec {
                name: "joint".into(),
                streams: vec![Stream::Video, Stream::Action, Stream::Und],
                num_layers: cfg.num_layers(),
                num_stages: FlowConfig::motus().num_steps,
                tracks: vec![
                    TrackSpec::new("video", [1, c, f, h, w], 2),
                    TrackSpec::new("action", [1, cfg.action.num_actions, cfg.action.action_dim], 1),
                ],
                prepare_layers: 0,
            }],
            observation: vec![
                FieldSpec::new("latent", [1, c, 1, h, w]),
                FieldSpec::new("state", [cfg.action.state_dim]),
                FieldSpec::new("vlm", [1, vlm_tokens, cfg.und.vlm_dim]),
                FieldSpec::new("image", image),
            ],
            device: model.device().clone(),
        };
        let inputs = RawInputs { cameras: Vec::new(), state_dim: cfg.action.state_dim, frame_max: 255.0 };
        Self {
            model,
            code: None,
            instruction: None,
            prompt_prefix: SCENE_PREFIX.to_string(),
            flow: FlowConfig::motus(),
            latent_frames: f,
            action_range: None,
            spec,
            inputs,
            graphs: SegmentGraphs::new(false, &candle_core::Device::Cpu),
        }
    }

    /// The pixel road: the cameras through the VAE and the VLM (the image a multiple of the VAE
    /// stride; the latent grid follows from it).
    pub fn with_encoders(mut self, encoders: MotusEncoders) -> Result<Self> {
        let s = encoders.vae.config().spatial_stride();
        let (h, w) = encoders.preprocess.size;
        if !h.is_multiple_of(s) || !w.is_multiple_of(s) {
            return Err(PolicyError::Usage(format!("motus: a {h}×{w} image is not a multiple of the VAE stride {s}")));
        }
        let video = &mut self.spec.branches[0].tracks[0].shape;
        (video[3], video[4]) = (h / s, w / s);
        let state_dim = self.model.config().action.state_dim;
        self.spec.observation = vec![FieldSpec::new("image", [3, h, w]), FieldSpec::new("state", [state_dim])];
        let p = &encoders.preprocess;
        self.inputs.cameras = vec![
            Camera { name: CAMERAS[0].into(), size: p.head },
            Camera { name: CAMERAS[1].into(), size: p.wrist_raw },
            Camera { name: CAMERAS[2].into(), size: p.wrist_raw },
        ];
        self.code = Some(MotusCode::Encoders(encoders));
        Ok(self)
    }

    /// The block-DCT road (module docs): the two cameras side by side must be the video
    /// track's latent grid and channels, the stand-in's width the und adapter's input.
    pub fn with_dct(mut self, dct: MotusDct) -> Result<Self> {
        let cfg = self.model.config();
        let (side, video) = (dct.code.latent_side(), &mut self.spec.branches[0].tracks[0].shape);
        if (dct.code.channels(), side, 2 * side) != (video[1], video[3], video[4]) {
            return Err(PolicyError::Usage(format!(
                "motus: two DCT-coded {0}² cameras side by side give {1} × {side} × {2} latents, the DiT expects {3} × {4} × {5}",
                dct.code.image_size(),
                dct.code.channels(),
                2 * side,
                video[1],
                video[3],
                video[4]
            )));
        }
        if dct.vlm.width()? != cfg.und.vlm_dim {
            return Err(PolicyError::Usage(format!(
                "motus: the VLM stand-in gives {}-wide features, the und adapter reads {}",
                dct.vlm.width()?,
                cfg.und.vlm_dim
            )));
        }
        let s = dct.code.image_size();
        let state_dim = cfg.action.state_dim;
        self.spec.observation = vec![
            FieldSpec::new(ROW_CAMERAS[0], [3, s, s]),
            FieldSpec::new(ROW_CAMERAS[1], [3, s, s]),
            FieldSpec::new("state", [state_dim]),
        ];
        self.inputs.cameras = ROW_CAMERAS.iter().map(|name| Camera { name: name.to_string(), size: (s, s) }).collect();
        self.inputs.frame_max = 1.0;
        self.code = Some(MotusCode::Dct(dct));
        Ok(self)
    }

    /// Prompts are `prefix + instruction` (the RoboTwin scene prefix by default; `""`: the
    /// instruction as it is, for instruction encoders keyed by it).
    pub fn with_prompt_prefix(mut self, prefix: &str) -> Self {
        self.prompt_prefix = prefix.to_string();
        self
    }

    /// The per-dimension action range (max − min of the dataset statistics): the OR `state`
    /// component divides state differences by it (floored by the profile).
    pub fn with_stats(mut self, stats: &DatasetStats) -> Result<Self> {
        let dims = self.model.config().action.action_dim;
        let span: Vec<f32> = stats.range(&["action", "actions"], dims)?.span().iter().map(|v| *v as f32).collect();
        self.action_range = Some(Tensor::from_vec(span, dims, &self.spec.device)?);
        Ok(self)
    }

    /// The per-dimension action range `[state_dim]` as a tensor.
    pub fn with_action_range(mut self, range: Tensor) -> Self {
        self.action_range = Some(range);
        self
    }

    /// On a CUDA device, runs every segment of coupled groups as a CUDA graph, captured at its
    /// first call ([`wamachine_core::graphs`]). A no-op on the CPU and in builds without the
    /// `cuda` feature.
    pub fn with_cuda_graphs(mut self, on: bool) -> Self {
        self.graphs = SegmentGraphs::new(on, &self.spec.device);
        self
    }

    /// Whether the group segments run as CUDA graphs.
    pub fn cuda_graphs(&self) -> bool {
        self.graphs.is_on()
    }

    /// The flow schedule (e.g. `FlowConfig::motus().with_precision(Bf16Linspace)`).
    pub fn with_flow(mut self, flow: FlowConfig) -> Self {
        self.flow = flow;
        self.spec.branches[0].num_stages = flow.num_steps;
        self
    }

    pub fn model(&self) -> &Motus {
        &self.model
    }

    pub fn flow(&self) -> FlowConfig {
        self.flow
    }

    /// The bound instruction's text context.
    pub fn text(&self) -> Option<&Arc<TextContext>> {
        self.instruction.as_ref().map(|i| &i.context)
    }

    /// `c0` and the VLM features of an observation: its `latent` and `vlm`, or the encoders'
    /// outputs for its cameras.
    fn encode(&self, observation: &Observation, instruction: &Instruction) -> ModelResult<(Tensor, Tensor)> {
        if let (Ok(latent), Ok(vlm)) = (observation.get("latent"), observation.get("vlm")) {
            return Ok((latent.clone(), vlm.clone()));
        }
        let enc = match self.code.as_ref().ok_or("motus: a latent-level adapter needs `latent` and `vlm`")? {
            MotusCode::Encoders(enc) => enc,
            MotusCode::Dct(dct) => {
                let latent = dct.code.observation_latent(observation)?;
                let vlm = dct.vlm.features(&instruction.embedding, &latent).map_err(model_err)?;
                return Ok((latent, vlm));
            }
        };
        let image = observation.get("image")?;
        let latent = enc.vae.encode(&image.affine(2.0, -1.0)?.unsqueeze(1)?.unsqueeze(0)?)?;
        let shape = &self.spec.branches[0].tracks[0].shape;
        let (_, _, _, h, w) = latent.dims5()?;
        if (h, w) != (shape[3], shape[4]) {
            return Err(ModelError::msg(format!(
                "motus: the VAE gave a {h}×{w} latent, the DiT expects {}×{}",
                shape[3], shape[4]
            )));
        }
        Ok((latent, enc.vlm_features(&instruction.prompt, image)?))
    }
}

impl WamModel for MotusAdapter {
    type Condition = Condition;
    type StepCtx = StepContext;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, observation: &Observation) -> ModelResult<Condition> {
        let instruction = self.instruction.as_ref().ok_or("motus: no instruction bound")?;
        let (latent, vlm) = self.encode(observation, instruction)?;
        let vlm = VlmFeatures::new(vlm)?;
        let state = observation.get("state")?.to_dtype(DType::F32)?;
        let state = state.reshape((1, self.model.config().action.state_dim))?;
        Ok(self.model.condition(&vlm, instruction.context.clone(), &state, &latent, self.latent_frames)?)
    }

    fn solver(&self, _branch: usize, track: usize, cond: &Condition) -> ModelResult<Box<dyn Solver>> {
        let s = FlowEuler::new(self.flow)?.with_finite_check(false);
        Ok(if track == 0 {
            Box::new(s.with_post_step(Frame0Reset::new(cond.cond_latent().clone())))
        } else {
            Box::new(s)
        })
    }

    fn embed(&self, _branch: usize, input: &StepInput, cond: &Condition) -> ModelResult<(Hidden, StepContext)> {
        let (v, a) = (&input.tracks[0], &input.tracks[1]);
        let input = MotusInput { video: v.latent.clone(), action: a.latent.clone(), t_video: v.time, t_action: a.time };
        Ok(self.model.embed(&input, cond)?)
    }

    fn blocks(
        &self,
        _branch: usize,
        h: Hidden,
        layers: Range<usize>,
        ctx: &StepContext,
        cond: &Condition,
    ) -> ModelResult<Hidden> {
        Ok(self.graphs.run(h, layers, ctx, cond, |h, l, s, c| self.model.blocks(h, l, s, c))?)
    }

    fn output(
        &self,
        _branch: usize,
        h: Hidden,
        ctx: &StepContext,
        _input: &StepInput,
        cond: &Condition,
    ) -> ModelResult<Vec<Tensor>> {
        let out = self.model.output(h, ctx, cond)?;
        Ok(vec![out.video, out.action])
    }

    /// The action chunk `[N, A]`: absolute joint-position targets, executed as they are.
    fn readout(&self, samples: &[BranchSample], _cond: &Condition) -> ModelResult<Tensor> {
        let branch = samples.first().ok_or("no sample")?;
        Ok(branch.tracks[1].squeeze(0)?.to_dtype(DType::F32)?)
    }

    fn action_track(&self) -> Option<(usize, usize)> {
        Some((0, 1))
    }

    /// The video stream's observation tokens (latent frame 0, the `image`); the future frames'
    /// tokens query.
    fn token_map(&self, _branch: usize) -> Option<TokenMap> {
        let shape = &self.spec.branches[0].tracks[0].shape;
        let [_, ph, pw] = self.model.config().video.patch_size;
        let (frames, hp, wp) = (shape[2], shape[3] / ph, shape[4] / pw);
        let image = self.spec.observation.iter().find(|f| f.name == "image")?.shape.clone();
        if image.len() != 3 || image[1] % hp != 0 || image[2] % wp != 0 {
            return None;
        }
        let fields = vec![FieldTokens { field: "image".into(), grid: (hp, wp), rows: (0..hp * wp).collect() }];
        Some(TokenMap { stream: Stream::Video, fields, queries: (hp * wp..frames * hp * wp).collect() })
    }

    fn forecast(
        &self,
        samples: &[BranchSample],
        _cond: &Condition,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        let sample = samples.first().ok_or("no sample")?;
        let enc = match &self.code {
            None => return Ok(None),
            Some(MotusCode::Encoders(enc)) => enc,
            Some(MotusCode::Dct(dct)) => {
                let video = sample.tracks[0].to_dtype(DType::F32)?;
                let i = predicted_frame(dct.replan_steps, dct.video_ratio, video.dim(2)?);
                return Ok(Some(dct.code.forecast(&video.narrow(2, i, 1)?, current)?));
            }
        };
        let video = enc.vae.decode(&sample.tracks[0].to_dtype(DType::F32)?)?;
        let last = video.dim(2)? - 1;
        let image = ((video.narrow(2, last, 1)?.squeeze(2)?.squeeze(0)? + 1.0)? * 0.5)?;
        let actions = sample.tracks[1].to_dtype(DType::F32)?.squeeze(0)?;
        let state = actions.get(actions.dim(0)? - 1)?;
        Ok(Some(Observation::new(current.index + 1).with("image", image).with("state", state)))
    }

    /// `image` as it is; `state` with the action range as its per-dimension divisor. On the DCT
    /// road `image` only: the two cameras side by side.
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        if let Some(MotusCode::Dct(_)) = &self.code {
            let row = |o: &Observation| -> ModelResult<Tensor> {
                Ok(Tensor::cat(&[o.get(ROW_CAMERAS[0])?, o.get(ROW_CAMERAS[1])?], 2)?)
            };
            return Ok(vec![ScoreInput {
                name: "image".into(),
                predicted: row(predicted)?,
                real: row(real)?,
                delta: None,
            }]);
        }
        let field = |name: &str, delta: Option<Tensor>| -> ModelResult<ScoreInput> {
            Ok(ScoreInput {
                name: name.into(),
                predicted: predicted.get(name)?.clone(),
                real: real.get(name)?.clone(),
                delta,
            })
        };
        Ok(vec![field("image", None)?, field("state", self.action_range.clone())?])
    }
}

impl Adapter for MotusAdapter {
    fn inputs(&self) -> &RawInputs {
        &self.inputs
    }

    fn prompt(&self, instruction: &str) -> String {
        format!("{}{instruction}", self.prompt_prefix)
    }

    fn with_instruction(&self, prompt: &str, text: &Tensor) -> Result<Self> {
        let context = Arc::new(self.model.text_context(text)?);
        let instruction = Instruction { prompt: prompt.to_string(), embedding: text.clone(), context };
        Ok(Self { instruction: Some(instruction), ..self.clone() })
    }

    fn preprocess(&self, raw: &RawObservation, index: u64) -> Result<Observation> {
        let code = self
            .code
            .as_ref()
            .ok_or_else(|| PolicyError::Usage("motus: a latent-level adapter takes model-input observations".into()))?;
        let dims = self.model.config().action.state_dim;
        check_state(&raw.state, dims)?;
        let state: Vec<f32> = raw.state.iter().map(|v| *v as f32).collect();
        let device = &self.spec.device;
        let state = Tensor::from_vec(state, dims, device)?;
        let enc = match code {
            MotusCode::Encoders(enc) => enc,
            MotusCode::Dct(dct) => {
                let s = dct.code.image_size();
                let mut obs = Observation::new(index).with("state", state);
                for camera in ROW_CAMERAS {
                    obs.insert(camera, raw.camera(camera, &ROW_CAMERAS)?.resize(s, s)?.to_chw(device)?);
                }
                return Ok(obs);
            }
        };
        let p = &enc.preprocess;
        let head = raw.camera("head", &CAMERAS)?.resize(p.head.0, p.head.1)?;
        let left = raw.camera("left_wrist", &CAMERAS)?;
        let right = raw.camera("right_wrist", &CAMERAS)?;
        let image = p.image(&head, left, right)?;
        Ok(Observation::new(index).with("image", image.to_chw(device)?).with("state", state))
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
