//! The baseline accelerators on every real architecture (small configs, seeded random weights,
//! synthetic camera frames through the whole road): each mode runs a short episode and leaves
//! its mark — RTI-DP's short later replans and single actions, RTC's VJPs and frozen actions,
//! VLA-Cache's reused token-layers (Cosmos: on the row-subset forward), BAC's reused layers.

use wamachine_policy::build::{self, BuildOptions, ModelId, Size};
use wamachine_policy::{run_episode, Environment, Mode, Policy, SyntheticScene};
use wamachine_stateful::{EpisodeReport, ModeDetails};

const REPLANS: usize = 2;

/// A short episode in `mode` (VLA-Cache: every patch counted as static, so that the drifting
/// synthetic frames still exercise the reuse).
fn episode(policy: &mut dyn Policy, mode: Mode) -> EpisodeReport {
    let mut profile = policy.profile().clone().with_mode(mode);
    if mode == Mode::VlaCache {
        profile.apply_override("baselines.vla_cache.similarity=-1.0").unwrap();
    }
    policy.set_profile(profile).unwrap();
    policy.set_compare_native(false);
    let inputs = policy.inputs().clone();
    let mut env = SyntheticScene::new(&inputs, 3, REPLANS + 1);
    run_episode(policy, &mut env as &mut dyn Environment, 0, REPLANS, &mut |_| ())
        .unwrap_or_else(|e| panic!("{} {}: {e}", policy.id(), mode.key()))
}

/// Every baseline mode on one architecture: the first replan is native in each (its layer
/// count the reference).
fn every_baseline_runs_on(id: ModelId) {
    let mut policy = build::any(id, &BuildOptions::cpu(Size::Small, 9)).unwrap().policy;
    let mut native_layers = None;
    for mode in [Mode::RtiDp, Mode::Rtc, Mode::VlaCache, Mode::Bac] {
        let report = episode(policy.as_mut(), mode);
        let recs = &report.records;
        assert_eq!(recs.len(), REPLANS, "{id} {}", mode.key());
        let native = *native_layers.get_or_insert(recs[0].layer_evals);
        let later = &recs[1..];
        let details = ModeDetails::aggregate(std::slice::from_ref(&report));
        match mode {
            Mode::RtiDp => assert!(later.iter().all(|r| r.layer_evals < native), "{id}: later replans are short"),
            Mode::Rtc => {
                assert!(later.iter().all(|r| r.vjp_ms > 0.0), "{id}: a VJP per guided step");
                assert!(recs.iter().all(|r| r.layer_evals == native), "{id}: native steps");
            }
            Mode::VlaCache => {
                let f = details.token_reuse_fraction.unwrap_or(0.0);
                assert!(f > 0.0 && f < 1.0, "{id}: static observation tokens reused ({f})");
            }
            Mode::Bac => {
                assert!(recs.iter().all(|r| r.layer_evals < native), "{id}: cached layers");
                assert!(recs.iter().all(|r| r.branches.iter().map(|b| b.skipped_layers).sum::<usize>() > 0));
            }
            _ => unreachable!(),
        }
    }
}

#[test]
fn every_baseline_runs_on_cosmos() {
    every_baseline_runs_on(ModelId::Cosmos);
}

#[test]
fn every_baseline_runs_on_fastwam() {
    every_baseline_runs_on(ModelId::Fastwam);
}

#[test]
fn every_baseline_runs_on_motus() {
    every_baseline_runs_on(ModelId::Motus);
}
