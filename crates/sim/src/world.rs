//! The task: goals, episode seeds, the world state and its dynamics, observations.
//!
//! Dynamics of one control step with action `a ∈ [−1, 1]²` (see [`World::step`]):
//!
//! ```text
//! agent:   v ← v + lag·(v_max·a − v)           p ← clamp(p + v + w(t))   (walls stop v)
//! wind:    w(t) = m·(cos(φ + ω·t), sin(φ + ω·t))                           (hidden)
//! target:  θ ← θ + turn·ξ, ξ ~ N(0,1)           q ← reflect(q + s·(cos θ, sin θ))   (hidden ξ)
//!          then targets closer than `target_repulsion` push each other apart
//! success: ‖p − q_goal‖ < success_radius for `hold_steps` consecutive steps
//! ```
//!
//! Every draw comes from one ChaCha8 stream seeded by the episode seed, and the draws do not
//! depend on the actions (three turn draws per step, always), so the target paths and the wind
//! are the same for every policy on a given seed: policies are compared on identical worlds.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, TaskConfig};
use crate::render::{render, Disk, Frame, View};

/// Number of goals the instruction selects among (one coloured target each).
pub const NUM_GOALS: usize = 3;
/// Agent state reported to the policy: position (2) and velocity / v_max (2).
pub const PROPRIO_DIM: usize = 4;
/// Commanded velocity per axis, in [−1, 1].
pub const ACTION_DIM: usize = 2;
/// Width of the fixed "text embedding" of an instruction ([`Goal::context`]).
pub const CONTEXT_DIM: usize = 8;
/// Tokens of the text context: the instruction token, then one all-zero padding token (as
/// Cosmos's T5 context is zero-padded and not masked, so attending to the instruction token
/// is a real choice of the cross-attention).
pub const CONTEXT_TOKENS: usize = 2;

/// One action: commanded velocity / v_max per axis, clipped to [−1, 1] by the world.
pub type Action = [f32; ACTION_DIM];

/// The instruction: which coloured target to reach.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Goal {
    Red,
    Green,
    Blue,
}

impl Goal {
    pub const ALL: [Goal; NUM_GOALS] = [Goal::Red, Goal::Green, Goal::Blue];

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn from_index(index: usize) -> Option<Goal> {
        Self::ALL.get(index).copied()
    }

    /// The instruction text (what a T5 prompt would be).
    pub fn instruction(self) -> &'static str {
        match self {
            Goal::Red => "reach the red disk and stay on it",
            Goal::Green => "reach the green disk and stay on it",
            Goal::Blue => "reach the blue disk and stay on it",
        }
    }

    /// Render colour of the goal's target (linear RGB in [0, 1]).
    pub fn color(self) -> [f32; 3] {
        match self {
            Goal::Red => [0.95, 0.20, 0.15],
            Goal::Green => [0.20, 0.85, 0.25],
            Goal::Blue => [0.20, 0.40, 1.00],
        }
    }

    /// The fixed "text embedding" standing in for T5: a one-hot vector of width
    /// [`CONTEXT_DIM`] (index = [`Goal::index`], the other entries zero).
    pub fn context(self) -> [f32; CONTEXT_DIM] {
        let mut c = [0.0; CONTEXT_DIM];
        c[self.index()] = 1.0;
        c
    }

    /// The text context `[CONTEXT_TOKENS, CONTEXT_DIM]` row-major: [`Goal::context`], then
    /// zero padding.
    pub fn context_tokens(self) -> Vec<f32> {
        let mut t = vec![0.0; CONTEXT_TOKENS * CONTEXT_DIM];
        t[..CONTEXT_DIM].copy_from_slice(&self.context());
        t
    }
}

/// Which seeds an episode comes from. Training demonstrations and profile tuning use
/// [`Split::Train`]; reported numbers use [`Split::Heldout`]. The two seed sets are disjoint
/// (different hash domains).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Heldout,
}

/// One episode: the seed of its world and the instruction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub seed: u64,
    pub goal: Goal,
}

impl EpisodeSpec {
    pub fn new(seed: u64, goal: Goal) -> Self {
        Self { seed, goal }
    }

    /// Episode `index` of a split: the seed hashes (split, index); goals cycle red, green,
    /// blue so every block of three episodes is balanced.
    pub fn of(split: Split, index: u64) -> Self {
        let domain = match split {
            Split::Train => 0x7124_1A11,
            Split::Heldout => 0x4E1D_0077,
        };
        Self { seed: mix(mix(domain) ^ index), goal: Goal::ALL[(index % NUM_GOALS as u64) as usize] }
    }

    /// Episodes `start..start + count` of a split.
    pub fn range(split: Split, start: u64, count: u64) -> Vec<Self> {
        (start..start + count).map(|i| Self::of(split, i)).collect()
    }
}

/// SplitMix64 finalizer (seed derivation).
pub(crate) fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// What a policy observes at the start of a chunk.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskObservation {
    /// Control step the observation was taken at (0 = episode start).
    pub step: usize,
    /// The third-person camera (whole arena), RGB.
    pub image: Frame,
    /// The agent-centred camera, RGB.
    pub wrist: Frame,
    /// Agent position (x, y) in [−1, 1] and velocity / v_max in [−1, 1].
    pub proprio: [f32; PROPRIO_DIM],
    /// The instruction.
    pub goal: Goal,
}

/// Result of one control step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// The episode has succeeded (at this step or earlier).
    pub success: bool,
    /// Success, or the step limit reached.
    pub done: bool,
}

#[derive(Clone, Debug, PartialEq)]
struct Agent {
    pos: [f64; 2],
    vel: [f64; 2],
}

#[derive(Clone, Debug, PartialEq)]
struct Target {
    pos: [f64; 2],
    heading: f64,
    speed: f64,
}

#[derive(Clone, Debug, PartialEq)]
struct Wind {
    magnitude: f64,
    phase: f64,
    rate: f64,
}

impl Wind {
    fn at(&self, step: usize) -> [f64; 2] {
        let a = self.phase + self.rate * step as f64;
        [self.magnitude * a.cos(), self.magnitude * a.sin()]
    }
}

/// The full (privileged) state of one episode.
#[derive(Clone, Debug)]
pub struct World {
    cfg: TaskConfig,
    spec: EpisodeSpec,
    step: usize,
    agent: Agent,
    targets: [Target; NUM_GOALS],
    wind: Wind,
    rng: ChaCha8Rng,
    frozen: bool,
    on_target: usize,
    success_step: Option<usize>,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Rejection-samples a point in [−b, b]² that passes `ok`; after 1000 tries the last draw
/// (deterministic either way).
fn sample_point(rng: &mut ChaCha8Rng, b: f64, ok: impl Fn([f64; 2]) -> bool) -> [f64; 2] {
    let mut p = [0.0; 2];
    for _ in 0..1000 {
        p = [rng.random_range(-b..=b), rng.random_range(-b..=b)];
        if ok(p) {
            break;
        }
    }
    p
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        rng.random_range(lo..=hi)
    } else {
        lo
    }
}

impl World {
    /// The world of an episode at step 0, generated from its seed.
    pub fn new(cfg: &TaskConfig, spec: EpisodeSpec) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let mut placed: Vec<[f64; 2]> = Vec::with_capacity(NUM_GOALS);
        for _ in 0..NUM_GOALS {
            let p = sample_point(&mut rng, cfg.target_bound, |p| {
                placed.iter().all(|&q| dist(p, q) >= cfg.target_min_separation)
            });
            placed.push(p);
        }
        let targets = std::array::from_fn(|k| Target {
            pos: placed[k],
            heading: rng.random_range(0.0..std::f64::consts::TAU),
            speed: uniform(&mut rng, cfg.target_speed.lo, cfg.target_speed.hi),
        });
        let goal_pos = placed[spec.goal.index()];
        let wall = 1.0 - cfg.agent_radius;
        let pos = sample_point(&mut rng, wall, |p| dist(p, goal_pos) >= cfg.start_min_distance);
        let s = cfg.agent_initial_speed * cfg.agent_max_speed;
        let vel = [uniform(&mut rng, -s, s), uniform(&mut rng, -s, s)];
        let wind = Wind {
            magnitude: uniform(&mut rng, cfg.wind.lo, cfg.wind.hi),
            phase: rng.random_range(0.0..std::f64::consts::TAU),
            rate: uniform(&mut rng, -cfg.wind_turn, cfg.wind_turn),
        };
        Ok(Self {
            cfg: cfg.clone(),
            spec,
            step: 0,
            agent: Agent { pos, vel },
            targets,
            wind,
            rng,
            frozen: false,
            on_target: 0,
            success_step: None,
        })
    }

    /// A copy whose targets stand still and whose wind is off: what a policy that only saw
    /// the current observation can believe about the future (the targets' positions are in
    /// the image, the agent's state in the proprio, and the agent model is known). The
    /// open-loop baseline dead-reckons its agent in this copy.
    pub fn frozen(&self) -> Self {
        Self { frozen: true, ..self.clone() }
    }

    pub fn config(&self) -> &TaskConfig {
        &self.cfg
    }

    pub fn spec(&self) -> EpisodeSpec {
        self.spec
    }

    pub fn goal(&self) -> Goal {
        self.spec.goal
    }

    /// Control steps taken so far.
    pub fn step_index(&self) -> usize {
        self.step
    }

    pub fn agent_position(&self) -> [f64; 2] {
        self.agent.pos
    }

    /// Agent velocity in arena units per step.
    pub fn agent_velocity(&self) -> [f64; 2] {
        self.agent.vel
    }

    pub fn target_position(&self, goal: Goal) -> [f64; 2] {
        self.targets[goal.index()].pos
    }

    /// Distance from the agent to the instructed target.
    pub fn goal_distance(&self) -> f64 {
        dist(self.agent.pos, self.target_position(self.goal()))
    }

    /// The step at which the episode succeeded, if it has.
    pub fn success_step(&self) -> Option<usize> {
        self.success_step
    }

    pub fn success(&self) -> bool {
        self.success_step.is_some()
    }

    /// Success or the step limit reached.
    pub fn done(&self) -> bool {
        self.success() || self.step >= self.cfg.max_steps
    }

    /// The agent state as the policy sees it: position and velocity / v_max.
    pub fn proprio(&self) -> [f32; PROPRIO_DIM] {
        let v = self.cfg.agent_max_speed;
        let (p, u) = (self.agent.pos, self.agent.vel);
        [p[0] as f32, p[1] as f32, (u[0] / v) as f32, (u[1] / v) as f32]
    }

    fn target_disks(&self) -> Vec<Disk> {
        Goal::ALL
            .iter()
            .map(|&g| Disk {
                center: self.targets[g.index()].pos,
                radius: self.cfg.target_radius,
                color: g.color(),
                alpha: 1.0,
            })
            .collect()
    }

    /// The third-person ("primary") camera: the whole arena, the three targets, then the
    /// agent on top.
    pub fn render_primary(&self) -> Frame {
        let mut disks = self.target_disks();
        disks.push(Disk {
            center: self.agent.pos,
            radius: self.cfg.agent_radius,
            color: AGENT_COLOR,
            alpha: AGENT_ALPHA,
        });
        render(self.cfg.image_size, View::ARENA, &disks)
    }

    /// The agent-centred ("wrist") camera: a window of half-width `wrist_half_width` that
    /// moves with the agent (the agent itself, always at the centre, is not drawn).
    pub fn render_wrist(&self) -> Frame {
        let view = View { center: self.agent.pos, half_width: self.cfg.wrist_half_width };
        render(self.cfg.image_size, view, &self.target_disks())
    }

    /// The observation at the current step.
    pub fn observe(&self) -> TaskObservation {
        TaskObservation {
            step: self.step,
            image: self.render_primary(),
            wrist: self.render_wrist(),
            proprio: self.proprio(),
            goal: self.goal(),
        }
    }

    /// Advances one control step (module docs). Non-finite action entries count as 0. Stepping
    /// past the end is allowed (the world keeps moving); [`StepOutcome::done`] says when a
    /// rollout should stop.
    pub fn step(&mut self, action: Action) -> StepOutcome {
        let cfg = &self.cfg;
        let a = action.map(|x| if x.is_finite() { x.clamp(-1.0, 1.0) as f64 } else { 0.0 });
        let wind = if self.frozen { [0.0; 2] } else { self.wind.at(self.step) };
        let wall = 1.0 - cfg.agent_radius;
        for i in 0..2 {
            let v = self.agent.vel[i] + cfg.agent_lag * (cfg.agent_max_speed * a[i] - self.agent.vel[i]);
            let p = self.agent.pos[i] + v + wind[i];
            let clamped = p.clamp(-wall, wall);
            // A wall absorbs the velocity component that pushes into it.
            self.agent.vel[i] = if clamped != p && v * p.signum() > 0.0 { 0.0 } else { v };
            self.agent.pos[i] = clamped;
        }
        if !self.frozen {
            self.move_targets();
        }
        self.step += 1;
        if self.success_step.is_none() {
            if self.goal_distance() < self.cfg.success_radius {
                self.on_target += 1;
            } else {
                self.on_target = 0;
            }
            if self.on_target >= self.cfg.hold_steps {
                self.success_step = Some(self.step);
            }
        }
        StepOutcome { success: self.success(), done: self.done() }
    }

    fn move_targets(&mut self) {
        let b = self.cfg.target_bound;
        for t in &mut self.targets {
            let xi: f64 = self.rng.sample(StandardNormal);
            t.heading += self.cfg.target_turn * xi;
            let mut p = [t.pos[0] + t.speed * t.heading.cos(), t.pos[1] + t.speed * t.heading.sin()];
            // Reflect off the bound: mirror the position, mirror the heading.
            if p[0].abs() > b {
                p[0] = (2.0 * b * p[0].signum() - p[0]).clamp(-b, b);
                t.heading = std::f64::consts::PI - t.heading;
            }
            if p[1].abs() > b {
                p[1] = (2.0 * b * p[1].signum() - p[1]).clamp(-b, b);
                t.heading = -t.heading;
            }
            t.pos = p;
        }
        let r = self.cfg.target_repulsion;
        for i in 0..NUM_GOALS {
            for j in i + 1..NUM_GOALS {
                let (pi, pj) = (self.targets[i].pos, self.targets[j].pos);
                let d = dist(pi, pj);
                if d < r && d > 1e-9 {
                    let push = 0.5 * (r - d) / d;
                    let delta = [(pi[0] - pj[0]) * push, (pi[1] - pj[1]) * push];
                    for k in 0..2 {
                        self.targets[i].pos[k] = (pi[k] + delta[k]).clamp(-b, b);
                        self.targets[j].pos[k] = (pj[k] - delta[k]).clamp(-b, b);
                    }
                }
            }
        }
    }
}

/// The agent is drawn white and slightly transparent, so a target under it stays visible.
const AGENT_COLOR: [f32; 3] = [1.0, 1.0, 1.0];
const AGENT_ALPHA: f32 = 0.7;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_are_disjoint_and_balanced() {
        let train = EpisodeSpec::range(Split::Train, 0, 300);
        let held = EpisodeSpec::range(Split::Heldout, 0, 300);
        for t in &train {
            assert!(held.iter().all(|h| h.seed != t.seed));
        }
        for g in Goal::ALL {
            assert_eq!(train.iter().filter(|s| s.goal == g).count(), 100);
        }
    }

    #[test]
    fn context_is_one_hot() {
        for g in Goal::ALL {
            let c = g.context();
            assert_eq!(c.iter().sum::<f32>(), 1.0);
            assert_eq!(c[g.index()], 1.0);
            assert_eq!(Goal::from_index(g.index()), Some(g));
        }
    }

    #[test]
    fn initial_layout_respects_the_constraints() {
        let cfg = TaskConfig::reacher();
        for spec in EpisodeSpec::range(Split::Train, 0, 200) {
            let w = World::new(&cfg, spec).unwrap();
            for i in 0..NUM_GOALS {
                for j in i + 1..NUM_GOALS {
                    let d = dist(w.targets[i].pos, w.targets[j].pos);
                    assert!(d >= cfg.target_min_separation, "seed {}: targets {i},{j} at {d}", spec.seed);
                }
            }
            assert!(w.goal_distance() >= cfg.start_min_distance);
            for x in w.proprio() {
                assert!((-1.0..=1.0).contains(&x));
            }
        }
    }

    #[test]
    fn frozen_world_keeps_targets_still_and_has_no_wind() {
        let cfg = TaskConfig::reacher();
        let mut w = World::new(&cfg, EpisodeSpec::of(Split::Train, 3)).unwrap().frozen();
        let before: Vec<_> = Goal::ALL.iter().map(|&g| w.target_position(g)).collect();
        let p0 = w.agent_position();
        w.agent.vel = [0.0; 2];
        for _ in 0..10 {
            w.step([0.0, 0.0]);
        }
        let after: Vec<_> = Goal::ALL.iter().map(|&g| w.target_position(g)).collect();
        assert_eq!(before, after);
        assert_eq!(w.agent_position(), p0);
    }

    #[test]
    fn walls_hold_the_agent_and_targets() {
        let cfg = TaskConfig::reacher();
        let mut w = World::new(&cfg, EpisodeSpec::of(Split::Train, 5)).unwrap();
        for _ in 0..200 {
            w.step([1.0, -1.0]);
            let p = w.agent_position();
            assert!(p[0] <= 1.0 - cfg.agent_radius && p[1] >= -1.0 + cfg.agent_radius);
            for g in Goal::ALL {
                let q = w.target_position(g);
                assert!(q[0].abs() <= cfg.target_bound && q[1].abs() <= cfg.target_bound);
            }
        }
        assert!((w.agent_position()[0] - (1.0 - cfg.agent_radius)).abs() < 1e-12);
    }
}
