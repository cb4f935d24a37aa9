//! Demonstrations in the training layout of the video-and-action models (Fast-WAM-IDM, Motus):
//! clips of `horizon` consecutive actions with the video frames every `stride` control steps
//! over them (frame 0 = the observation the clip starts at), as Fast-WAM trains on 33-step
//! LIBERO clips (32 actions, a frame every 4 steps) and Motus on 16-action RoboTwin clips.
//!
//! The demonstrator acts closed loop as it always does (a chunk of `task.chunk` actions per
//! observation); a clip starts at every observation it acted on, and its later actions are the
//! demonstrator's next chunks, so a clip is what the demonstrator did over the next `horizon`
//! steps. The world keeps moving past the episode's end ([`World::step`]) until the last clip
//! is complete.
//!
//! [`Demonstrations`] holds the recorded episodes as training data: every frame block-DCT coded
//! with the two cameras side by side (`[primary | wrist]`), and draws [`ClipBatch`]es of clips.

use candle_core::{Device, Tensor};
use wamachine_policy::dct::{dct_terms, DctImageCode, LatentStats};
use wamachine_policy::PolicyError;

use crate::config::TaskConfig;
use crate::controller::{full_chunk, Controller, EpisodeOutcome, Expert, SimError};
use crate::tiny::train::TrainError;
use crate::world::{
    Action, EpisodeSpec, Split, TaskObservation, World, ACTION_DIM, CONTEXT_DIM, CONTEXT_TOKENS, PROPRIO_DIM,
};

/// One recorded episode: the observations every `stride` steps and every action.
#[derive(Clone, Debug)]
pub struct ClipEpisode {
    pub spec: EpisodeSpec,
    pub outcome: EpisodeOutcome,
    /// Control steps between recorded observations.
    pub stride: usize,
    /// Actions per clip.
    pub horizon: usize,
    /// The observation at step `stride·i`.
    pub observations: Vec<TaskObservation>,
    /// The action executed at every step.
    pub actions: Vec<Action>,
    /// The first step of every clip (the observations the demonstrator acted on).
    pub starts: Vec<usize>,
}

impl ClipEpisode {
    /// The recorded observations of the clip starting at `start`: steps `start, start + stride,
    /// …, start + horizon`.
    pub fn frames(&self, start: usize) -> &[TaskObservation] {
        let first = start / self.stride;
        &self.observations[first..=first + self.horizon / self.stride]
    }

    /// The clip's actions, steps `start..start + horizon`.
    pub fn clip_actions(&self, start: usize) -> &[Action] {
        &self.actions[start..start + self.horizon]
    }
}

/// Records one episode of `policy` as clips (module docs). `stride` must divide `task.chunk`
/// and `horizon`.
pub fn record_clips<P: Controller + ?Sized>(
    task: &TaskConfig,
    horizon: usize,
    stride: usize,
    spec: EpisodeSpec,
    policy: &mut P,
) -> Result<ClipEpisode, SimError> {
    if stride == 0 || !task.chunk.is_multiple_of(stride) || !horizon.is_multiple_of(stride) {
        return Err(SimError::Invalid(format!(
            "clips: stride {stride} must divide the chunk {} and the horizon {horizon}",
            task.chunk
        )));
    }
    let mut world = World::new(task, spec)?;
    policy.reset(&spec);
    let (mut observations, mut actions, mut starts) = (Vec::new(), Vec::new(), Vec::new());
    let mut outcome: Option<EpisodeOutcome> = None;
    // after the episode: until the last clip's horizon is recorded
    while outcome.is_none() || world.step_index() < starts.last().map_or(0, |s| s + horizon) {
        let step = world.step_index();
        let obs = world.observe();
        let chunk = full_chunk(policy, &obs, &world, task.chunk)?;
        if outcome.is_none() {
            starts.push(step);
        }
        for (k, &a) in chunk.iter().enumerate() {
            if k % stride == 0 {
                observations.push(if k == 0 { obs.clone() } else { world.observe() });
            }
            let done = world.step(a).done;
            actions.push(a);
            if done && outcome.is_none() {
                outcome = Some(EpisodeOutcome {
                    spec,
                    success: world.success(),
                    steps: world.step_index(),
                    replans: starts.len(),
                    final_distance: world.goal_distance(),
                });
            }
        }
    }
    observations.push(world.observe());
    let outcome = outcome.expect("the loop runs until the episode has ended");
    Ok(ClipEpisode { spec, outcome, stride, horizon, observations, actions, starts })
}

/// A model's clip layout: its image code (`block × block` pixel blocks, DCT orders up to
/// `dct_max_order`) and its clips (`horizon` actions, a frame every `stride` steps).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClipLayout {
    pub block: usize,
    pub dct_max_order: usize,
    pub horizon: usize,
    pub stride: usize,
}

impl ClipLayout {
    /// Latent channels: three colours × the kept DCT terms.
    pub fn latent_channels(&self) -> usize {
        3 * dct_terms(self.dct_max_order)
    }

    /// Latent video frames: the observation and one every `stride` steps of the horizon,
    /// `1 + horizon / stride`.
    pub fn latent_frames(&self) -> usize {
        1 + self.horizon / self.stride.max(1)
    }

    /// The latent grid `(frames, height, width)` of a clip's video on `task`: an `S×S` camera
    /// becomes an `S/f × S/f` latent, the two cameras side by side `S/f × 2S/f`.
    pub fn latent_grid(&self, task: &TaskConfig) -> (usize, usize, usize) {
        let side = task.image_size / self.block.max(1);
        (self.latent_frames(), side, 2 * side)
    }

    /// The image code of `task`'s frames under the latent standardisation `stats`.
    pub fn image_code(&self, task: &TaskConfig, stats: LatentStats) -> Result<DctImageCode, PolicyError> {
        DctImageCode::new(self.block, self.dct_max_order, task.image_size, stats)
    }

    /// Checks the layout against the task: the DCT block against the image (an even latent side
    /// for the patch 2), and the clips (the executed `task.chunk` actions end on a video frame and
    /// leave actions to predict). The errors name the fields of the specs that hold the layout
    /// (`block`, `dct_max_order`, `action_horizon`, `frame_stride`).
    pub fn validate(&self, task: &TaskConfig) -> Result<(), String> {
        let f = self.block;
        if f == 0 || !task.image_size.is_multiple_of(f) || !(task.image_size / f).is_multiple_of(2) {
            return Err(format!(
                "block {f} must divide image_size {} into an even latent side (patch 2)",
                task.image_size
            ));
        }
        if self.dct_max_order > 2 * (f - 1) || dct_terms(self.dct_max_order) > f * f {
            return Err(format!("dct_max_order {} does not fit an {f}×{f} block", self.dct_max_order));
        }
        let (horizon, stride) = (self.horizon, self.stride);
        if stride == 0 || !horizon.is_multiple_of(stride) || !task.chunk.is_multiple_of(stride) {
            return Err(format!(
                "frame_stride {stride} must divide action_horizon {horizon} and the executed chunk {}",
                task.chunk
            ));
        }
        if horizon < task.chunk {
            return Err(format!(
                "action_horizon {horizon} is shorter than the {} actions executed per replan",
                task.chunk
            ));
        }
        Ok(())
    }
}

/// A batch of clips: video latents `[B, C, T, H, W]` (frame 0 the observation), the goal's text
/// context `[B, M, Dc]`, the proprio at the clip's start `[B, P]`, actions `[B, horizon, A]`.
#[derive(Clone)]
pub struct ClipBatch {
    pub video: Tensor,
    pub text: Tensor,
    pub proprio: Tensor,
    pub actions: Tensor,
}

/// A recorded episode as training data: every recorded frame's latent `[C, H, 2W]` (the two
/// cameras side by side), its proprio, and the episode's actions.
struct EpisodeData {
    latents: Vec<f32>,
    proprio: Vec<[f32; PROPRIO_DIM]>,
    actions: Vec<Action>,
    context: Vec<f32>,
    stride: usize,
}

impl EpisodeData {
    fn new(code: &DctImageCode, ep: &ClipEpisode) -> Self {
        let latents =
            ep.observations.iter().flat_map(|o| code.encode_row(&[&o.image.to_image(), &o.wrist.to_image()])).collect();
        Self {
            latents,
            proprio: ep.observations.iter().map(|o| o.proprio).collect(),
            actions: ep.actions.clone(),
            context: ep.spec.goal.context_tokens(),
            stride: ep.stride,
        }
    }
}

/// The expert's demonstrations as training data: the image code fitted on their frames, the
/// episodes, every clip (episode, start step) and the expert's success rate.
pub struct Demonstrations {
    code: DctImageCode,
    layout: ClipLayout,
    episodes: Vec<EpisodeData>,
    clips: Vec<(usize, usize)>,
    success_rate: f64,
}

impl Demonstrations {
    /// Records the expert's clips of train-split episodes `0..episodes` and fits the latent
    /// statistics on the frames of the first `stats_episodes`.
    pub fn record(
        task: &TaskConfig,
        layout: &ClipLayout,
        episodes: u64,
        stats_episodes: u64,
    ) -> Result<Self, TrainError> {
        let record = |i: u64| {
            record_clips(task, layout.horizon, layout.stride, EpisodeSpec::of(Split::Train, i), &mut Expert::default())
        };
        let mut images = Vec::new();
        for i in 0..stats_episodes.clamp(1, episodes) {
            for o in record(i)?.observations {
                images.extend([o.image.to_image(), o.wrist.to_image()]);
            }
        }
        let stats = LatentStats::fit(layout.block, layout.dct_max_order, task.image_size, &images);
        drop(images);
        let code = layout.image_code(task, stats).map_err(|e| TrainError::Invalid(e.to_string()))?;
        let (mut data, mut clips, mut successes) = (Vec::new(), Vec::new(), 0usize);
        for i in 0..episodes {
            let ep = record(i)?;
            successes += usize::from(ep.outcome.success);
            clips.extend(ep.starts.iter().map(|&s| (data.len(), s)));
            data.push(EpisodeData::new(&code, &ep));
        }
        if clips.is_empty() {
            return Err(TrainError::Invalid("no demonstration clips".into()));
        }
        let success_rate = successes as f64 / episodes.max(1) as f64;
        Ok(Self { code, layout: *layout, episodes: data, clips, success_rate })
    }

    /// The image code, its statistics fitted on the demonstrations.
    pub fn code(&self) -> &DctImageCode {
        &self.code
    }

    /// Every clip: (episode, start step).
    pub fn clips(&self) -> &[(usize, usize)] {
        &self.clips
    }

    /// The expert's success rate over the recorded episodes.
    pub fn success_rate(&self) -> f64 {
        self.success_rate
    }

    /// The batch of clips `picks` (episode, start step).
    pub fn batch(&self, picks: &[(usize, usize)], device: &Device) -> candle_core::Result<ClipBatch> {
        let (c, side) = (self.code.channels(), self.code.latent_side());
        let (t, hw, horizon) = (self.layout.latent_frames(), 2 * side * side, self.layout.horizon);
        let (mut video, mut text, mut proprio, mut actions) = (Vec::new(), Vec::new(), Vec::new(), Vec::<f32>::new());
        for &(e, start) in picks {
            let ep = &self.episodes[e];
            let first = start / ep.stride;
            // [T, C, H·W] frames → [C, T, H·W]
            for k in 0..c {
                for f in first..first + t {
                    let at = (f * c + k) * hw;
                    video.extend_from_slice(&ep.latents[at..at + hw]);
                }
            }
            text.extend_from_slice(&ep.context);
            proprio.extend_from_slice(&ep.proprio[first]);
            actions.extend(ep.actions[start..start + horizon].iter().flatten());
        }
        let b = picks.len();
        Ok(ClipBatch {
            video: Tensor::from_vec(video, (b, c, t, side, 2 * side), device)?,
            text: Tensor::from_vec(text, (b, CONTEXT_TOKENS, CONTEXT_DIM), device)?,
            proprio: Tensor::from_vec(proprio, (b, PROPRIO_DIM), device)?,
            actions: Tensor::from_vec(actions, (b, horizon, ACTION_DIM), device)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::rollout;

    #[test]
    fn clips_replay_the_closed_loop_episode() {
        let task = TaskConfig::reacher();
        for index in 0..3 {
            let spec = EpisodeSpec::of(Split::Train, index);
            let ep = record_clips(&task, 16, 4, spec, &mut Expert::default()).unwrap();
            // the episode part is exactly the expert's closed-loop rollout
            assert_eq!(ep.outcome, rollout(&task, spec, &mut Expert::default()).unwrap());
            assert_eq!(ep.starts.len(), ep.outcome.replans);
            let mut world = World::new(&task, spec).unwrap();
            for (step, &a) in ep.actions.iter().enumerate() {
                if step % 4 == 0 {
                    assert_eq!(ep.observations[step / 4], world.observe(), "step {step}");
                }
                world.step(a);
            }
            for &s in &ep.starts {
                assert_eq!(ep.frames(s).len(), 5);
                assert_eq!(ep.frames(s)[0].step, s);
                assert_eq!(ep.frames(s)[4].step, s + 16);
                assert_eq!(ep.clip_actions(s).len(), 16);
            }
        }
        assert!(record_clips(&task, 16, 3, EpisodeSpec::of(Split::Train, 0), &mut Expert::default()).is_err());
    }
}
