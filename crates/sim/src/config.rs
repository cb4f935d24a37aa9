//! Every constant of the task in one place ([`TaskConfig::reacher`]), validated on use.
//!
//! Units: the arena is the square [−1, 1]²; one control step is the time unit, so speeds are in
//! arena units per step.

use serde::{Deserialize, Serialize};

/// An invalid task config; `field` names the offending value.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("task config field `{field}`: {reason}")]
    Invalid { field: &'static str, reason: String },
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { field, reason: reason.into() }
}

/// A closed interval `[lo, hi]` a per-episode parameter is drawn from uniformly.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Range {
    pub lo: f64,
    pub hi: f64,
}

impl Range {
    pub const fn new(lo: f64, hi: f64) -> Self {
        Self { lo, hi }
    }
}

/// Parameters of the moving-target reacher (see the crate docs for the dynamics).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    /// Side of the square RGB observation in pixels.
    pub image_size: usize,
    /// Half-width of the agent-centred ("wrist") camera window, arena units (0.5: a 2× zoom).
    pub wrist_half_width: f64,
    /// Actions per chunk: the policy is queried every `chunk` control steps and its whole
    /// chunk is executed open-loop (as LIBERO executes all 16 actions of Cosmos Policy).
    pub chunk: usize,
    /// Episode length limit in control steps.
    pub max_steps: usize,
    /// Agent disk radius (rendering only).
    pub agent_radius: f64,
    /// Agent speed at full command (|a_i| = 1), per axis.
    pub agent_max_speed: f64,
    /// First-order lag of the agent velocity toward the command: `v ← v + lag·(v_max·a − v)`.
    pub agent_lag: f64,
    /// |v_i| / v_max of the agent's initial velocity, drawn per axis.
    pub agent_initial_speed: f64,
    /// Target disk radius.
    pub target_radius: f64,
    /// Constant speed of each target, drawn per target.
    pub target_speed: Range,
    /// Standard deviation of the per-step change of a target's heading (rad): the hidden
    /// random turn that makes the motion unpredictable from any single frame.
    pub target_turn: f64,
    /// Targets move inside [−bound, bound]² and reflect off its edges.
    pub target_bound: f64,
    /// Minimum distance between target centres at the start of an episode.
    pub target_min_separation: f64,
    /// Targets closer than this push each other apart (keeps every target visible).
    pub target_repulsion: f64,
    /// Minimum distance between the agent and the instructed target at the start.
    pub start_min_distance: f64,
    /// Magnitude of the hidden drift ("wind") added to the agent position every step.
    pub wind: Range,
    /// Largest rotation rate of the wind direction (rad / step), drawn in [−x, x].
    pub wind_turn: f64,
    /// The agent counts as on the target while the centre distance is below this.
    pub success_radius: f64,
    /// Consecutive on-target steps that make the episode a success.
    pub hold_steps: usize,
}

impl TaskConfig {
    /// The task the tiny model is trained and evaluated on.
    pub fn reacher() -> Self {
        Self {
            image_size: 32,
            wrist_half_width: 0.5,
            chunk: 8,
            max_steps: 120,
            agent_radius: 0.08,
            agent_max_speed: 0.07,
            agent_lag: 0.5,
            agent_initial_speed: 0.5,
            target_radius: 0.11,
            target_speed: Range::new(0.012, 0.022),
            target_turn: 0.15,
            target_bound: 0.8,
            target_min_separation: 0.5,
            target_repulsion: 0.3,
            start_min_distance: 0.8,
            wind: Range::new(0.004, 0.012),
            wind_turn: 0.02,
            success_radius: 0.16,
            hold_steps: 6,
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.image_size < 4 {
            return Err(invalid("image_size", format!("{} is below 4 pixels", self.image_size)));
        }
        if self.chunk == 0 {
            return Err(invalid("chunk", "must be > 0"));
        }
        if self.max_steps < self.chunk {
            return Err(invalid("max_steps", format!("{} is shorter than one chunk ({})", self.max_steps, self.chunk)));
        }
        let positive = [
            ("wrist_half_width", self.wrist_half_width),
            ("agent_radius", self.agent_radius),
            ("agent_max_speed", self.agent_max_speed),
            ("target_radius", self.target_radius),
            ("target_bound", self.target_bound),
            ("success_radius", self.success_radius),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(field, format!("{v} must be finite and > 0")));
            }
        }
        if !(self.agent_lag > 0.0 && self.agent_lag <= 1.0) {
            return Err(invalid("agent_lag", format!("{} must be in (0, 1]", self.agent_lag)));
        }
        if !(0.0..=1.0).contains(&self.agent_initial_speed) {
            return Err(invalid("agent_initial_speed", format!("{} must be in [0, 1]", self.agent_initial_speed)));
        }
        if self.agent_radius >= 0.5 {
            return Err(invalid("agent_radius", format!("{} leaves no room in the arena", self.agent_radius)));
        }
        if self.target_bound >= 1.0 {
            return Err(invalid("target_bound", format!("{} must be < 1 (inside the arena)", self.target_bound)));
        }
        for (field, r) in [("target_speed", self.target_speed), ("wind", self.wind)] {
            if !(r.lo.is_finite() && r.hi.is_finite() && 0.0 <= r.lo && r.lo <= r.hi) {
                return Err(invalid(field, format!("[{}, {}] must satisfy 0 ≤ lo ≤ hi", r.lo, r.hi)));
            }
        }
        let non_negative = [
            ("target_turn", self.target_turn),
            ("target_min_separation", self.target_min_separation),
            ("target_repulsion", self.target_repulsion),
            ("start_min_distance", self.start_min_distance),
            ("wind_turn", self.wind_turn),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, format!("{v} must be finite and ≥ 0")));
            }
        }
        // Three targets at pairwise separation s fit in a square of side 2·bound when s ≤ 2·bound.
        if self.target_min_separation > self.target_bound * 2.0 {
            return Err(invalid("target_min_separation", "targets cannot be placed that far apart"));
        }
        if self.hold_steps == 0 {
            return Err(invalid("hold_steps", "must be > 0"));
        }
        Ok(())
    }
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self::reacher()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reacher_is_valid() {
        TaskConfig::reacher().validate().unwrap();
    }

    #[test]
    fn validation_names_the_field() {
        let mut cfg = TaskConfig::reacher();
        cfg.agent_lag = 0.0;
        assert!(matches!(cfg.validate(), Err(ConfigError::Invalid { field: "agent_lag", .. })));
        let mut cfg = TaskConfig::reacher();
        cfg.wind = Range::new(0.2, 0.1);
        assert!(matches!(cfg.validate(), Err(ConfigError::Invalid { field: "wind", .. })));
        let mut cfg = TaskConfig::reacher();
        cfg.max_steps = 3;
        assert!(matches!(cfg.validate(), Err(ConfigError::Invalid { field: "max_steps", .. })));
    }

    #[test]
    fn serde_round_trip() {
        let cfg = TaskConfig::reacher();
        let json = serde_json::to_string(&cfg).unwrap();
        assert_eq!(serde_json::from_str::<TaskConfig>(&json).unwrap(), cfg);
    }
}
