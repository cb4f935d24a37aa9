//! Policies on the task and the closed-loop rollout: the [`Expert`], the [`RandomPolicy`] and
//! the [`OpenLoop`] baseline wrapper, plus [`run_episode`] / [`evaluate`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::{ConfigError, TaskConfig};
use crate::world::{mix, Action, EpisodeSpec, Observation, World};

/// A failure of a policy or of a rollout.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("policy `{policy}` returned an empty chunk at step {step}")]
    EmptyChunk { policy: String, step: usize },
    #[error("policy `{policy}` failed at step {step}: {source}")]
    Policy {
        policy: String,
        step: usize,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// The error a policy's `act` returns (a learned policy's tensor errors, …).
pub type PolicyError = Box<dyn std::error::Error + Send + Sync>;

/// Something that maps the observation at the start of a chunk to the chunk's actions.
pub trait Policy {
    /// Short name for reports.
    fn name(&self) -> String;

    /// Called once before each episode.
    fn reset(&mut self, spec: &EpisodeSpec) {
        let _ = spec;
    }

    /// The next chunk (1..=`chunk` actions; extra actions are not executed). `world` is the
    /// privileged state: the expert reads the agent and target positions from it (both are
    /// visible in the observation too); learned and baseline policies must ignore it.
    fn act(&mut self, obs: &Observation, world: &World) -> Result<Vec<Action>, PolicyError>;
}

impl<P: Policy + ?Sized> Policy for &mut P {
    fn name(&self) -> String {
        (**self).name()
    }
    fn reset(&mut self, spec: &EpisodeSpec) {
        (**self).reset(spec)
    }
    fn act(&mut self, obs: &Observation, world: &World) -> Result<Vec<Action>, PolicyError> {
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

impl Policy for Expert {
    fn name(&self) -> String {
        "expert".into()
    }

    fn act(&mut self, _obs: &Observation, world: &World) -> Result<Vec<Action>, PolicyError> {
        let cfg = world.config();
        Ok(self.plan(cfg, world.agent_position(), world.agent_velocity(), world.target_position(world.goal())))
    }
}

/// Independent uniform actions in [−1, 1]² every step, seeded per episode.
#[derive(Clone, Debug)]
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl Default for RandomPolicy {
    fn default() -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(0) }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> String {
        "random".into()
    }

    fn reset(&mut self, spec: &EpisodeSpec) {
        self.rng = ChaCha8Rng::seed_from_u64(mix(spec.seed ^ 0x0BAD_5EED));
    }

    fn act(&mut self, _obs: &Observation, world: &World) -> Result<Vec<Action>, PolicyError> {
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

impl<P: Policy> Policy for OpenLoop<P> {
    fn name(&self) -> String {
        format!("open-loop({})", self.inner.name())
    }

    fn reset(&mut self, spec: &EpisodeSpec) {
        self.belief = None;
        self.inner.reset(spec);
    }

    fn act(&mut self, obs: &Observation, world: &World) -> Result<Vec<Action>, PolicyError> {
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

/// Runs one closed-loop episode: observe, query the policy for a chunk, execute it (stopping
/// at success or the step limit), repeat.
pub fn run_episode<P: Policy + ?Sized>(
    cfg: &TaskConfig,
    spec: EpisodeSpec,
    policy: &mut P,
) -> Result<EpisodeOutcome, SimError> {
    let mut world = World::new(cfg, spec)?;
    policy.reset(&spec);
    let mut replans = 0;
    while !world.done() {
        let obs = world.observe();
        let chunk = policy.act(&obs, &world).map_err(|source| SimError::Policy {
            policy: policy.name(),
            step: world.step_index(),
            source,
        })?;
        if chunk.is_empty() {
            return Err(SimError::EmptyChunk { policy: policy.name(), step: world.step_index() });
        }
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
    pub policy: String,
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Mean control steps of the successful episodes.
    pub mean_success_steps: f64,
    pub mean_replans: f64,
    pub outcomes: Vec<EpisodeOutcome>,
}

/// Runs every episode of `specs` with `policy`.
pub fn evaluate<P: Policy + ?Sized>(
    cfg: &TaskConfig,
    specs: &[EpisodeSpec],
    policy: &mut P,
) -> Result<Evaluation, SimError> {
    let outcomes = specs.iter().map(|&s| run_episode(cfg, s, policy)).collect::<Result<Vec<_>, _>>()?;
    let successes = outcomes.iter().filter(|o| o.success).count();
    let success_steps: usize = outcomes.iter().filter(|o| o.success).map(|o| o.steps).sum();
    let n = outcomes.len().max(1) as f64;
    Ok(Evaluation {
        policy: policy.name(),
        episodes: outcomes.len(),
        successes,
        success_rate: successes as f64 / n,
        mean_success_steps: if successes > 0 { success_steps as f64 / successes as f64 } else { 0.0 },
        mean_replans: outcomes.iter().map(|o| o.replans as f64).sum::<f64>() / n,
        outcomes,
    })
}
