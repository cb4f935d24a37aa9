//! Demonstrations in the shape the Cosmos layout trains on: per chunk, the observation
//! (image, proprio, instruction), the chunk of actions, the observation after the chunk
//! (future image, future proprio) and the value of that future state.

use crate::config::TaskConfig;
use crate::controller::{full_chunk, Controller, EpisodeOutcome, SimError};
use crate::world::{Action, EpisodeSpec, TaskObservation, World};

/// One training sample: what the policy saw, what it did for a whole chunk, and what followed.
#[derive(Clone, Debug)]
pub struct Sample {
    pub spec: EpisodeSpec,
    /// Control step of `observation`.
    pub step: usize,
    pub observation: TaskObservation,
    /// The chunk (exactly `chunk` actions).
    pub actions: Vec<Action>,
    /// The observation after all `chunk` actions were executed.
    pub future: TaskObservation,
    /// Value of the future state in [0, 1]: `γ^(steps from the future state to success)` for
    /// a successful episode (1 once it has succeeded), 0 for a failed one.
    pub value: f32,
}

/// Settings of the demonstration generator.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoConfig {
    /// Discount per control step of the value label.
    pub gamma: f64,
    /// Keep the samples of failed episodes (value 0) too.
    pub keep_failures: bool,
}

impl Default for DemoConfig {
    fn default() -> Self {
        Self { gamma: 0.97, keep_failures: true }
    }
}

/// Rolls out `policy` on one episode and records one [`Sample`] per chunk. Unlike
/// [`crate::rollout`] every chunk is executed to its end (the future observation is
/// always `chunk` steps ahead); the episode stops at the first chunk boundary at or after
/// success or the step limit.
pub fn demonstrate<P: Controller + ?Sized>(
    cfg: &TaskConfig,
    demo: &DemoConfig,
    spec: EpisodeSpec,
    policy: &mut P,
) -> Result<(Vec<Sample>, EpisodeOutcome), SimError> {
    let mut world = World::new(cfg, spec)?;
    policy.reset(&spec);
    let mut pending: Vec<(usize, TaskObservation, Vec<Action>, TaskObservation)> = Vec::new();
    while !world.done() {
        let obs = world.observe();
        let step = world.step_index();
        let chunk = full_chunk(policy, &obs, &world, cfg.chunk)?;
        for &a in &chunk {
            world.step(a);
        }
        pending.push((step, obs, chunk, world.observe()));
    }
    let outcome = EpisodeOutcome {
        spec,
        success: world.success(),
        steps: world.step_index(),
        replans: pending.len(),
        final_distance: world.goal_distance(),
    };
    if !outcome.success && !demo.keep_failures {
        return Ok((Vec::new(), outcome));
    }
    let samples = pending
        .into_iter()
        .map(|(step, observation, actions, future)| {
            let value = match world.success_step() {
                Some(s) => demo.gamma.powi(s.saturating_sub(future.step) as i32) as f32,
                None => 0.0,
            };
            Sample { spec, step, observation, actions, future, value }
        })
        .collect();
    Ok((samples, outcome))
}

/// Demonstrations of `policy` on every episode of `specs`, concatenated, with the outcomes.
pub fn demonstrations<P: Controller + ?Sized>(
    cfg: &TaskConfig,
    demo: &DemoConfig,
    specs: &[EpisodeSpec],
    policy: &mut P,
) -> Result<(Vec<Sample>, Vec<EpisodeOutcome>), SimError> {
    let mut samples = Vec::new();
    let mut outcomes = Vec::with_capacity(specs.len());
    for &spec in specs {
        let (s, o) = demonstrate(cfg, demo, spec, policy)?;
        samples.extend(s);
        outcomes.push(o);
    }
    Ok((samples, outcomes))
}
