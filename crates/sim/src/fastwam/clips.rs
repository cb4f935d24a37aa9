//! Demonstrations in Fast-WAM's training layout: clips of `horizon` consecutive actions with the
//! video frames every `stride` control steps over them (frame 0 = the observation the clip
//! starts at), as Fast-WAM trains on 33-step LIBERO clips (32 actions, a frame every 4 steps).
//!
//! The demonstrator acts closed loop as it always does (a chunk of `task.chunk` actions per
//! observation); a clip starts at every observation it acted on, and its later actions are the
//! demonstrator's next chunks, so a clip is what the demonstrator did over the next `horizon`
//! steps. The world keeps moving past the episode's end ([`World::step`]) until the last clip
//! is complete.

use crate::config::TaskConfig;
use crate::controller::{full_chunk, Controller, EpisodeOutcome, SimError};
use crate::world::{Action, EpisodeSpec, TaskObservation, World};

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::{rollout, Expert};
    use crate::world::Split;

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
