//! The noise policy (CONVENTIONS "Noise"): each (episode, replan) has its own seeded generator,
//! so native and stateful runs see identical noise whatever the prefixes draw. The generator of
//! replan t draws ε for every track of every branch, in branch order then track order, full
//! shapes, once — whether the replan starts from fresh noise or from the TR init (which uses ε
//! only on the slots outside M) — and the anticipatory prefix of replan t uses the same draw.
//!
//! Forced gate verdicts draw from a counter-based hash of (seed, episode, replan, salt) for OR
//! and (seed, episode, replan, branch, stage, path, salt) for RR, so they do not depend on the
//! order in which gates run.

use wamachine_solver::SeededNoise;

use crate::machine::PathKind;
use crate::profile::GateForce;

const SALT_OR: u64 = 0x4f52;
const SALT_RR: u64 = 0x5252;

/// SplitMix64 finalizer.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A 64-bit hash of a key sequence.
pub fn hash_keys(keys: &[u64]) -> u64 {
    keys.iter().fold(0x57A7_EF11_u64, |acc, &k| mix(acc ^ mix(k)))
}

/// The seed of the generator of replan `replan` of episode `episode`.
pub fn replan_seed(seed: u64, episode: u64, replan: usize) -> u64 {
    hash_keys(&[seed, episode, replan as u64])
}

/// The generator of one (episode, replan).
pub fn replan_noise(seed: u64, episode: u64, replan: usize) -> SeededNoise {
    SeededNoise::new(replan_seed(seed, episode, replan))
}

/// A uniform number in [0, 1) from a key sequence (53 bits).
pub fn uniform(keys: &[u64]) -> f64 {
    (hash_keys(keys) >> 11) as f64 / (1u64 << 53) as f64
}

/// The forced verdict of a gate (`None`: the gate decides). `keys` identify the gate instance.
pub fn forced_verdict(force: GateForce, keys: &[u64]) -> Option<bool> {
    match force {
        GateForce::Natural => None,
        GateForce::AlwaysAccept => Some(true),
        GateForce::AlwaysReject => Some(false),
        GateForce::Rate(p) => Some(uniform(keys) < p),
    }
}

/// What keys the randomness of one episode: the base seed and the episode index.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct EpisodeKey {
    pub seed: u64,
    pub episode: u64,
}

impl EpisodeKey {
    /// The generator of replan `replan`.
    pub fn replan_noise(&self, replan: usize) -> SeededNoise {
        replan_noise(self.seed, self.episode, replan)
    }

    /// The forced OR verdict of replan `replan`.
    pub fn forced_or(&self, force: GateForce, replan: usize) -> Option<bool> {
        forced_verdict(force, &[self.seed, self.episode, replan as u64, SALT_OR])
    }

    /// The forced RR verdict of the step of `branch` at `stage` on `path`.
    pub fn forced_rr(
        &self,
        force: GateForce,
        replan: usize,
        branch: usize,
        stage: usize,
        path: PathKind,
    ) -> Option<bool> {
        let keys = [self.seed, self.episode, replan as u64, branch as u64, stage as u64, path as u64, SALT_RR];
        forced_verdict(force, &keys)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_differ_and_repeat() {
        assert_eq!(replan_seed(1, 2, 3), replan_seed(1, 2, 3));
        assert_ne!(replan_seed(1, 2, 3), replan_seed(1, 2, 4));
        assert_ne!(replan_seed(1, 2, 3), replan_seed(1, 3, 3));
        assert_ne!(replan_seed(1, 2, 3), replan_seed(2, 2, 3));
    }

    #[test]
    fn bernoulli_rate_is_close() {
        let n = 20_000;
        let hits = (0..n).filter(|&i| forced_verdict(GateForce::Rate(0.816), &[7, i]).unwrap()).count();
        let rate = hits as f64 / n as f64;
        assert!((rate - 0.816).abs() < 0.01, "{rate}");
        assert_eq!(forced_verdict(GateForce::Rate(0.0), &[1]), Some(false));
        assert_eq!(forced_verdict(GateForce::Rate(1.0), &[1]), Some(true));
        assert_eq!(forced_verdict(GateForce::Natural, &[1]), None);
    }
}
