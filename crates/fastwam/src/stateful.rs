//! Fast-WAM-IDM under the stateful runtime: [`FastWamPolicy`] implements
//! [`wamachine_stateful::WamModel`] with two branches run one after the other, exactly as the
//! native [`crate::idm::replan`]:
//!
//! - branch 0 `video`: the [`VideoDit`](crate::VideoDit), one `Video` stream, track `video`
//!   `[1, C, T, H, W]` (time axis 2), shifted flow Euler with the frame-0 reset to the
//!   observation latent;
//! - branch 1 `action`: the [`ActionDit`](crate::ActionDit), one `Action` stream, track `action`
//!   `[1, S_a, A]` (time axis 1); its condition needs the final video latent, so
//!   `prepare_branch` runs the t = 0 prefill (counted as `video.num_layers` layer evaluations).
//!
//! Observation fields (everything model-side of the VAE and umT5):
//! - `latent` `[1, C, 1, H, W]`: the VAE latent of the current observation (video frame 0);
//! - `state` `[proprio_dim]`: the normalised proprio (spec §6.1), the context's proprio token;
//! - `primary`, `wrist` `[3, h, w]`: the camera images in [−1, 1], used only by the OR score.
//!
//! ψ needs the VAE decode of the future frame nearest the next observation (profile
//! `predicted_frame = "nearest"`); plug it in with [`FastWamPolicy::with_forecaster`].

use std::ops::Range;

use candle_core::{DType, Tensor};
use wamachine_core::{Hidden, SplitDit, Stream};
use wamachine_solver::{SchedulePrecision, Solver};
use wamachine_stateful::{
    BranchSample, BranchSpec, FieldSpec, Forecaster, ModelError, ModelResult, ModelSpec, Observation, StepInput,
    TrackSpec, WamModel,
};

use crate::action::{ActionCondition, ActionStep};
use crate::cache::PrefillCache;
use crate::idm;
use crate::model::{FastWam, StepInput as DitInput};
use crate::postprocess::{executable_actions, MinMax};
use crate::video::{VideoCondition, VideoStep};
#[cfg(feature = "cuda")]
use wamachine_core::graphs::BlockGraphs;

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

/// Fast-WAM-IDM as a [`WamModel`].
pub struct FastWamPolicy {
    model: FastWam,
    text: Tensor,
    precision: SchedulePrecision,
    actions: Option<MinMax>,
    spec: ModelSpec,
    forecaster: Option<Forecaster>,
    #[cfg(feature = "cuda")]
    graphs: Option<Graphs>,
}

/// CUDA graphs of both experts' block segments ([`FastWamPolicy::with_cuda_graphs`]).
#[cfg(feature = "cuda")]
struct Graphs {
    video: BlockGraphs<VideoStep, VideoCondition>,
    action: BlockGraphs<ActionStep, ActionCondition>,
}

impl FastWamPolicy {
    /// `text` `[1, L_t, text_dim]`: the umT5 embedding of the episode's prompt (padded rows
    /// zeroed); `image` the `[3, h, w]` size of each camera image in observations.
    pub fn new(model: FastWam, text: Tensor, image: [usize; 3]) -> Self {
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
            device: text.device().clone(),
        };
        Self {
            model,
            text,
            precision: SchedulePrecision::F32,
            actions: None,
            spec,
            forecaster: None,
            #[cfg(feature = "cuda")]
            graphs: None,
        }
    }

    /// On a CUDA device, runs every block segment of both experts as a CUDA graph, captured at
    /// its first call ([`wamachine_core::graphs`]): the action expert's 32 tokens make eager
    /// launches host-bound. A no-op on the CPU and in builds without the `cuda` feature.
    pub fn with_cuda_graphs(self, on: bool) -> Self {
        #[cfg(feature = "cuda")]
        {
            let device = self.spec.device.clone();
            let graphs = (on && device.is_cuda())
                .then(|| Graphs { video: BlockGraphs::new(&device), action: BlockGraphs::new(&device) });
            Self { graphs, ..self }
        }
        #[cfg(not(feature = "cuda"))]
        {
            let _ = on;
            self
        }
    }

    /// Whether the block segments run as CUDA graphs.
    pub fn cuda_graphs(&self) -> bool {
        #[cfg(feature = "cuda")]
        return self.graphs.is_some();
        #[cfg(not(feature = "cuda"))]
        false
    }

    /// The schedule's rounding (`Bf16Inputs` for the official bf16 eval).
    pub fn with_precision(mut self, precision: SchedulePrecision) -> Self {
        self.precision = precision;
        self
    }

    /// Post-processes chunks into executable actions (denormalised, gripper binarised).
    pub fn with_action_stats(mut self, stats: MinMax) -> Self {
        self.actions = Some(stats);
        self
    }

    /// The model's ψ.
    pub fn with_forecaster(mut self, forecaster: Forecaster) -> Self {
        self.forecaster = Some(forecaster);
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
        if let Some(g) = &self.graphs {
            return Ok(self.model.video().prefill_graphed(&g.video, latent, cond)?);
        }
        Ok(self.model.prefill(latent, cond)?)
    }

    /// `ctx = [text ; proprio_encoder(state)]` of an observation.
    pub fn context(&self, observation: &Observation) -> ModelResult<Tensor> {
        let state = observation.get("state")?;
        Ok(self
            .model
            .context(&self.text, &state.to_dtype(DType::F32)?.reshape((1, self.model.config().proprio_dim))?)?)
    }
}

impl WamModel for FastWamPolicy {
    type Condition = FastWamCondition;
    type StepCtx = FastWamStep;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, observation: &Observation) -> ModelResult<FastWamCondition> {
        let s = &self.model.config().sizes;
        let context = self.context(observation)?;
        let video = self.model.video_condition(&context, (s.latent_frames, s.latent_height, s.latent_width))?;
        let first_frame = observation.get("latent")?.clone();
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
                #[cfg(feature = "cuda")]
                if let Some(g) = &self.graphs {
                    return Ok(g.video.run(&h, layers, step, &cond.video, |h, l, s, c| video.blocks(h, l, s, c))?);
                }
                Ok(video.blocks(h, layers, step, &cond.video)?)
            }
            FastWamStep::Action(step) => {
                let cond = cond.action.as_ref().ok_or("the action branch ran before its prefill")?;
                #[cfg(feature = "cuda")]
                if let Some(g) = &self.graphs {
                    return Ok(g.action.run(&h, layers, step, cond, |h, l, s, c| action.blocks(h, l, s, c))?);
                }
                Ok(action.blocks(h, layers, step, cond)?)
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
        match &self.actions {
            None => Ok(chunk),
            Some(stats) => {
                let rows = executable_actions(&chunk, stats)?;
                let (n, a) = (rows.len(), rows.first().map_or(0, Vec::len));
                let flat: Vec<f32> = rows.into_iter().flatten().map(|v| v as f32).collect();
                Tensor::from_vec(flat, (n, a), chunk.device()).map_err(ModelError::from)
            }
        }
    }

    fn forecast(
        &self,
        samples: &[BranchSample],
        _cond: &FastWamCondition,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        match &self.forecaster {
            Some(f) => f(samples, current),
            None => Ok(None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use wamachine_core::golden::Golden;
    use wamachine_stateful::safety::During;
    use wamachine_stateful::*;

    use crate::config::Config;

    const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/fastwam");
    const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models");
    const SEED: u64 = 42;
    const EPISODE: u64 = 1;

    /// The golden 4 + 4-block model with the golden text context.
    fn policy() -> FastWamPolicy {
        let golden = Golden::open(GOLDEN).unwrap();
        let cfg = Config::from_golden_json(golden.config()).unwrap();
        let model = FastWam::load(&cfg, crate::verify::checkpoint_file(&golden), DType::F32, &Device::Cpu).unwrap();
        let text = golden.tensor("in.context_text").unwrap().clone();
        FastWamPolicy::new(model, text, [3, 4, 4])
    }

    /// `models/fastwam.toml` fitted to the golden 4-block branches and the 8-action chunk:
    /// splits (1, 2, 3, 4); the action shift 2 instead of 10 (10 of 32 executed → 2 of 8).
    fn profile(overrides: &[&str]) -> Profile {
        let mut p = Profile::for_model(MODELS, "fastwam").unwrap();
        p.apply_overrides([
            "branch.video.split={ q = 1, s = 2, e = 3, L = 4 }",
            "branch.action.split={ q = 1, s = 2, e = 3, L = 4 }",
            "branch.action.track.action.shift=2",
        ])
        .unwrap();
        p.apply_overrides(overrides.iter().copied()).unwrap();
        p
    }

    const HARNESS: conformance::Harness = conformance::Harness { seed: SEED, episode: EPISODE };

    /// The crate's own native IDM replan (`idm::replan`) of an observation with the noise of
    /// replan `t` (video drawn first, then actions).
    fn native(policy: &FastWamPolicy, obs: &Observation, t: usize) -> Vec<f32> {
        let spec = policy.spec();
        let mut noise = noise::replan_noise(SEED, EPISODE, t);
        let video = noise.standard_normal(spec.branches[0].tracks[0].shape.as_slice(), &Device::Cpu).unwrap();
        let action = noise.standard_normal(spec.branches[1].tracks[0].shape.as_slice(), &Device::Cpu).unwrap();
        let context = policy.context(obs).unwrap();
        let r = idm::replan(policy.model(), &context, obs.get("latent").unwrap(), &video, &action, policy.precision())
            .unwrap();
        r.actions.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn stateful_equals_native_bit_for_bit_when_everything_rejects() {
        let p = policy();
        let report =
            HARNESS.assert_native_when_everything_rejects(policy(), profile(&[]), 6, |obs, t| native(&p, obs, t));
        // no_tr keeps the native rebinding stage: every rejected prefix ran 6 video calls (the
        // last record also holds the prefix nobody consumed).
        for r in &report.records[1..] {
            let extra = if r.unconsumed_prefix { 6 } else { 0 };
            let counts = (r.branches[0].anticipatory_steps, r.branches[0].steps, r.branches[1].steps);
            assert_eq!(counts, (6 + extra, 16 + extra, 10));
        }
    }

    #[test]
    fn the_reported_layer_evaluations_are_the_ones_run() {
        let per_replan = HARNESS.assert_reported_layers_were_run(policy(), profile(&[]), 16);
        println!("{per_replan:.1} layer evaluations per replan");
    }

    #[test]
    fn layer_evaluations_drop_as_the_profile_predicts() {
        let (report, _) = HARNESS.assert_layer_accounting(policy(), profile(&[]), 16);
        println!("{:?}", ModeDetails::aggregate(std::slice::from_ref(&report)));
    }

    #[test]
    fn non_finite_values_fall_back_to_native() {
        let faults = [
            Fault {
                replan: 1,
                target: FaultTarget::ModelOutput { branch: 1, track: 0, stage: 7, during: During::Foreground },
            },
            Fault { replan: 2, target: FaultTarget::Endpoint { branch: 1, track: 0 } },
            Fault { replan: 5, target: FaultTarget::MiddleResidual { branch: 0, during: During::Prefix } },
        ];
        let expected =
            [(1, NonFiniteSource::ModelOutput), (3, NonFiniteSource::Endpoint), (5, NonFiniteSource::MiddleResidual)];
        let p = policy();
        let profile = profile(&["rr.force=reject", "or.force=accept", "or.kappa_max=100"]);
        HARNESS.assert_fallbacks(policy(), profile, 7, &faults, &expected, |obs, t| native(&p, obs, t));
    }
}
