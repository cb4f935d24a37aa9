//! Closed-loop episodes on the road: an [`Environment`] hands out raw observations and executes
//! action chunks; [`run_episode`] drives a [`Policy`] against it — act, start the anticipatory
//! prefix, execute, repeat — and returns the engine's [`EpisodeReport`] with the task outcome.

use wamachine_stateful::{ActionChunk, EpisodeReport};

use crate::error::{PolicyError, Result};
use crate::observation::RawObservation;
use crate::policy::{Policy, PolicyOutput};

/// The first observation of an episode and its instruction.
#[derive(Clone, Debug)]
pub struct EpisodeStart {
    pub instruction: String,
    pub observation: RawObservation,
}

/// The result of executing an action chunk.
#[derive(Clone, Debug)]
pub enum EnvStep {
    /// The next real observation.
    Next(RawObservation),
    /// The episode ended (with its success, if the environment knows it).
    Done { success: Option<bool> },
}

/// Where raw observations come from, and where actions go (a simulator, a robot, a synthetic
/// scene).
pub trait Environment {
    /// Starts episode `episode`.
    fn reset(&mut self, episode: u64) -> Result<EpisodeStart>;

    /// The predicted next observation after `actions`, if the environment has one; the policy
    /// then runs its prefix under it instead of the model's own ψ.
    fn forecast(&mut self, actions: &ActionChunk) -> Option<RawObservation> {
        let _ = actions;
        None
    }

    /// Executes the chunk and returns the next observation.
    fn execute(&mut self, actions: &ActionChunk) -> Result<EnvStep>;
}

/// Runs episode `episode` of `env` with `policy`: act, anticipate (under the environment's
/// forecast, else the model's ψ), execute, until the environment is done or `max_replans`
/// chunks were produced (no prefix starts after the last one). `tick` sees every replan.
pub fn run_episode(
    policy: &mut dyn Policy,
    env: &mut dyn Environment,
    episode: u64,
    max_replans: usize,
    tick: &mut dyn FnMut(&PolicyOutput),
) -> Result<EpisodeReport> {
    let start = env.reset(episode)?;
    policy.begin(&start.instruction, episode)?;
    let mut observation = start.observation;
    let mut replans = 0;
    let success = loop {
        let out = policy.act(&observation)?;
        replans += 1;
        tick(&out);
        if replans >= max_replans {
            break None;
        }
        let forecast = env.forecast(&out.actions);
        policy.anticipate(forecast.as_ref())?;
        match env.execute(&out.actions)? {
            EnvStep::Next(next) => observation = next,
            EnvStep::Done { success } => break success,
        }
    };
    policy.finish(success)?.ok_or_else(|| PolicyError::Usage("the episode ended before it began".into()))
}
