//! Controllers on the task and their closed-loop rollout: the scripted [`Expert`], the
//! [`RandomController`] and [`OpenLoop`] baselines, a road policy as a controller
//! ([`PolicyController`]), plus [`rollout`] / [`evaluate`]. A controller may read the privileged
//! world state; learned models run as [`wamachine_policy::Policy`] on the road.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use wamachine_policy::Policy;

use crate::config::{ConfigError, TaskConfig};
use crate::env::raw_observation;
use crate::world::{mix, Action, EpisodeSpec, TaskObservation, World};

/// A failure of a controller or of a rollout.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Settings that do not fit together (e.g. a clip layout and the task's chunk).
    #[error("{0}")]
    Invalid(String),
    #[error("controller `{controller}` returned an empty chunk at step {step}")]
    EmptyChunk { controller: String, step: usize },
    #[error("controller `{controller}` failed at step {step}: {source}")]
    Controller {
        controller: String,
        step: usize,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// The error a controller's `act` returns (a learned policy's errors, …).
pub type ControllerError = Box<dyn std::error::Error + Send + Sync>;

/// Something that maps the observation at the start of a chunk to the chunk's actions.
pub trait Controller {
    /// Short name for reports.
    fn name(&self) -> String;

    /// Called once before each episode.
    fn reset(&mut self, spec: &EpisodeSpec) {
        let _ = spec;
    }

    /// The next chunk (1..=`chunk` actions; extra actions are not executed). `world` is the
    /// privileged state: the expert reads the agent and target positions from it (both are
    /// visible in the observation too); learned and baseline policies must ignore it.
    fn act(&mut self, obs: &TaskObservation, world: &World) -> Result<Vec<Action>, ControllerError>;
}

impl<P: Controller + ?Sized> Controller for &mut P {
    fn name(&self) -> String {
        (**self).name()
    }
    fn reset(&mut self, spec: &EpisodeSpec) {
        (**self).reset(spec)
    }
    fn act(&mut self, obs: &TaskObservation, world: &World) -> Result<Vec<Action>, ControllerError> {
        (**self).act(obs, world)
    }
}

/// The scripted expert. Each chunk is planned from what the observation shows — the agent's
/// position and velocity and the instructed target's *current* position — by rolling the
/// agent's (known, wind-free) dynamics forward with a saturated proportional controller that
/// commands the velocity `v* = g·(q − p̂)`, |v*| ≤ v_max, and cancels the lag exactly
/// (`a = (v* − (1 − lag)·v̂) / (lag·v_max)`, clipped to [−1, 1]). The chunk is therefore a
/// deterministic function of the observation (what a learned policy can imitate); closing the
/// loop every chunk absorbs the target motion and the wind it does not model.
#[derive(Clone, Debug)]
pub struct Expert {
    /// Fraction of the remaining offset the commanded velocity closes per step.
    pub gain: f64,
}

impl Default for Expert {
    fn default() -> Self {
        Self { gain: 0.5 }
    }
}

impl Expert {
    /// The chunk for an agent at `pos` with velocity `vel` (per step) and a target at `target`.
    pub fn plan(&self, cfg: &TaskConfig, pos: [f64; 2], vel: [f64; 2], target: [f64; 2]) -> Vec<Action> {
        let (vmax, lag) = (cfg.agent_max_speed, cfg.agent_lag);
        let wall = 1.0 - cfg.agent_radius;
        let (mut p, mut v) = (pos, vel);
        let mut chunk = Vec::with_capacity(cfg.chunk);
        for _ in 0..cfg.chunk {
            let mut want = [self.gain * (target[0] - p[0]), self.gain * (target[1] - p[1])];
            let norm = (want[0] * want[0] + want[1] * want[1]).sqrt();
            if norm > vmax {
                want = [want[0] * vmax / norm, want[1] * vmax / norm];
            }
            let mut a = [0f32; 2];
            for i in 0..2 {
                let ai = ((want[i] - (1.0 - lag) * v[i]) / (lag * vmax)).clamp(-1.0, 1.0);
                a[i] = ai as f32;
                v[i] += lag * (vmax * ai - v[i]);
                p[i] = (p[i] + v[i]).clamp(-wall, wall);
            }
            chunk.push(a);
        }
        chunk
    }
}

impl Controller for Expert {
    fn name(&self) -> String {
        "expert".into()
    }

    fn act(&mut self, _obs: &TaskObservation, world: &World) -> Result<Vec<Action>, ControllerError> {
        let cfg = world.config();
        Ok(self.plan(cfg, world.agent_position(), world.agent_velocity(), world.target_position(world.goal())))
    }
}

/// Independent uniform actions in [−1, 1]² every step, seeded per episode.
#[derive(Clone, Debug)]
pub struct RandomController {
    rng: ChaCha8Rng,
}

impl Default for RandomController {
    fn default() -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(0) }
    }
}

impl Controller for RandomController {
    fn name(&self) -> String {
        "random".into()
    }

    fn reset(&mut self, spec: &EpisodeSpec) {
        self.rng = ChaCha8Rng::seed_from_u64(mix(spec.seed ^ 0x0BAD_5EED));
    }

    fn act(&mut self, _obs: &TaskObservation, world: &World) -> Result<Vec<Action>, ControllerError> {
        Ok((0..world.config().chunk)
            .map(|_| [self.rng.random_range(-1.0..=1.0), self.rng.random_range(-1.0..=1.0)])
            .collect())
    }
}

/// The open-loop baseline: the wrapped policy sees the real first observation only. Every
/// later chunk is planned on the policy's *belief* — the first observation's world frozen
/// ([`World::frozen`]: targets where the first image shows them, no wind) with the agent
/// dead-reckoned through the chunks already issued — rendered like a real observation, so any
/// policy (the expert, a learned model) can be wrapped. It is the best a policy that ignores
/// every observation after the first can do with the known agent dynamics.
#[derive(Clone, Debug)]
pub struct OpenLoop<P> {
    inner: P,
    belief: Option<World>,
}

impl<P> OpenLoop<P> {
    pub fn new(inner: P) -> Self {
        Self { inner, belief: None }
    }

    pub fn into_inner(self) -> P {
        self.inner
    }
}

impl<P: Controller> Controller for OpenLoop<P> {
    fn name(&self) -> String {
        format!("open-loop({})", self.inner.name())
    }

    fn reset(&mut self, spec: &EpisodeSpec) {
        self.belief = None;
        self.inner.reset(spec);
    }

    fn act(&mut self, obs: &TaskObservation, world: &World) -> Result<Vec<Action>, ControllerError> {
        let belief = self.belief.get_or_insert_with(|| world.frozen());
        let chunk = if belief.step_index() == 0 {
            self.inner.act(obs, belief)?
        } else {
            // The belief at the step the real observation was taken (rollouts stop mid-chunk
            // only at the end of an episode).
            let seen = belief.observe();
            self.inner.act(&seen, belief)?
        };
        for &a in chunk.iter().take(belief.config().chunk) {
            belief.step(a);
        }
        Ok(chunk)
    }
}

/// A road policy as a controller: it sees the controller's observations (e.g. an
/// [`OpenLoop`] belief) as raw observations and returns its chunk; each episode is a new
/// episode of the policy (its noise index counts up from 0).
pub struct PolicyController<'a> {
    policy: &'a mut dyn Policy,
    pending: Option<EpisodeSpec>,
    episode: u64,
}

impl<'a> PolicyController<'a> {
    pub fn new(policy: &'a mut dyn Policy) -> Self {
        Self { policy, pending: None, episode: 0 }
    }
}

impl Controller for PolicyController<'_> {
    fn name(&self) -> String {
        self.policy.id().to_string()
    }

    fn reset(&mut self, spec: &EpisodeSpec) {
        self.pending = Some(*spec);
    }

    fn act(&mut self, obs: &TaskObservation, _world: &World) -> Result<Vec<Action>, ControllerError> {
        if let Some(spec) = self.pending.take() {
            self.policy.begin(spec.goal.instruction(), self.episode)?;
            self.episode += 1;
        }
        let out = self.policy.act(&raw_observation(obs))?;
        Ok(out.actions.values.chunks(2).map(|a| [a[0], a.get(1).copied().unwrap_or(0.0)]).collect())
    }
}

/// How one episode ended.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EpisodeOutcome {
    pub spec: EpisodeSpec,
    pub success: bool,
    /// Control steps executed.
    pub steps: usize,
    /// Policy queries (chunks).
    pub replans: usize,
    /// Distance to the instructed target when the episode ended.
    pub final_distance: f64,
}

/// The controller's chunk for `obs` at the world's current step; its error and an empty chunk
/// are reported with the controller's name and the step.
pub(crate) fn next_chunk<P: Controller + ?Sized>(
    policy: &mut P,
    obs: &TaskObservation,
    world: &World,
) -> Result<Vec<Action>, SimError> {
    let step = world.step_index();
    let chunk =
        policy.act(obs, world).map_err(|source| SimError::Controller { controller: policy.name(), step, source })?;
    if chunk.is_empty() {
        return Err(SimError::EmptyChunk { controller: policy.name(), step });
    }
    Ok(chunk)
}

/// `next_chunk`'s chunk at exactly `len` actions: cut, or a short one padded with its last
/// action (the world executes what a demonstration records).
pub(crate) fn full_chunk<P: Controller + ?Sized>(
    policy: &mut P,
    obs: &TaskObservation,
    world: &World,
    len: usize,
) -> Result<Vec<Action>, SimError> {
    let mut chunk = next_chunk(policy, obs, world)?;
    let last = *chunk.last().expect("next_chunk refuses empty chunks");
    chunk.resize(len, last);
    Ok(chunk)
}

/// Runs one closed-loop episode: observe, query the policy for a chunk, execute it (stopping
/// at success or the step limit), repeat.
pub fn rollout<P: Controller + ?Sized>(
    cfg: &TaskConfig,
    spec: EpisodeSpec,
    policy: &mut P,
) -> Result<EpisodeOutcome, SimError> {
    let mut world = World::new(cfg, spec)?;
    policy.reset(&spec);
    let mut replans = 0;
    while !world.done() {
        let chunk = next_chunk(policy, &world.observe(), &world)?;
        replans += 1;
        for &a in chunk.iter().take(cfg.chunk) {
            if world.step(a).done {
                break;
            }
        }
    }
    Ok(EpisodeOutcome {
        spec,
        success: world.success(),
        steps: world.step_index(),
        replans,
        final_distance: world.goal_distance(),
    })
}

/// Success statistics of a policy over a set of episodes.
#[derive(Clone, Debug, Serialize)]
pub struct Evaluation {
    pub controller: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Mean control steps of the successful episodes.
    pub mean_success_steps: f64,
    pub mean_replans: f64,
    pub outcomes: Vec<EpisodeOutcome>,
}

/// Runs every episode of `specs` with `policy`.
pub fn evaluate<P: Controller + ?Sized>(
    cfg: &TaskConfig,
    specs: &[EpisodeSpec],
    policy: &mut P,
) -> Result<Evaluation, SimError> {
    let outcomes = specs.iter().map(|&s| rollout(cfg, s, policy)).collect::<Result<Vec<_>, _>>()?;
    let successes = outcomes.iter().filter(|o| o.success).count();
    let success_steps: usize = outcomes.iter().filter(|o| o.success).map(|o| o.steps).sum();
    let n = outcomes.len().max(1) as f64;
    Ok(Evaluation {
        controller: policy.name(),
        episodes: outcomes.len(),
        successes,
        success_rate: successes as f64 / n,
        mean_success_steps: if successes > 0 { success_steps as f64 / successes as f64 } else { 0.0 },
        mean_replans: outcomes.iter().map(|o| o.replans as f64).sum::<f64>() / n,
        outcomes,
    })
}
