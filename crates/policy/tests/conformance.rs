//! The conformance checks of every adapter at latent level on its golden config
//! (`tests/golden/<model>`, the official-code weights): a recorded closed-loop episode in the
//! synthetic environment equals the model crate's own native sampler bit for bit when every
//! mechanism declines, the reported layer evaluations are the ones run and drop as the profile
//! predicts, and non-finite values fall back to native.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::Golden;
use wamachine_cosmos::{Config as CosmosConfig, Denoiser};
use wamachine_fastwam::{idm, Config as FastWamConfig, FastWam};
use wamachine_motus::{Config as MotusConfig, MotusSolver, VlmFeatures};
use wamachine_policy::{Adapter, CosmosAdapter, FastWamAdapter, MotusAdapter};
use wamachine_stateful::safety::During;
use wamachine_stateful::*;

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden");
const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models");

fn golden(id: &str) -> Golden {
    Golden::open(Path::new(GOLDEN).join(id)).unwrap()
}

/// `models/<id>.toml` with `fit` (the golden depth) and `overrides`.
fn profile(id: &str, fit: &[&str], overrides: &[&str]) -> Profile {
    let mut p = Profile::for_model(MODELS, id).unwrap();
    p.apply_overrides(fit.iter().copied()).unwrap();
    p.apply_overrides(overrides.iter().copied()).unwrap();
    p
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

mod cosmos {
    use super::*;

    const SEED: u64 = 195;
    const EPISODE: u64 = 2;
    const HARNESS: conformance::Harness = conformance::Harness { seed: SEED, episode: EPISODE };

    /// The golden 4-block model with the golden text context.
    fn adapter() -> CosmosAdapter {
        let golden = golden("cosmos");
        let cfg = CosmosConfig::from_golden_json(golden.config()).unwrap();
        let dit = wamachine_cosmos::verify::load_golden(golden.dir(), &cfg, DType::F32, &Device::Cpu).unwrap();
        let text = golden.tensor("den.in.crossattn_emb").unwrap().clone();
        CosmosAdapter::new(Denoiser::new(dit), [3, 8, 8]).with_text(text)
    }

    /// `models/cosmos.toml` fitted to the 4-block, 3-frame golden model: split (1, 2, 3, 4),
    /// TR scope = the generated frames.
    fn profile(overrides: &[&str]) -> Profile {
        let tc = adapter().denoiser().layout().conditioning_frames;
        let scope = format!("branch.joint.track.joint.scope={tc}..");
        super::profile("cosmos", &["branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }", &scope], overrides)
    }

    /// The crate's own native replan (`sampler::sample`, official solver settings) of an
    /// observation with the noise of replan `t`.
    fn native(adapter: &CosmosAdapter, golden_text: &Tensor, obs: &Observation, t: usize) -> Vec<f32> {
        let den = adapter.denoiser();
        let cfg = den.dit().config();
        let layout = den.layout();
        let (b, c, frames, h, w) = layout.latent_shape(cfg, 1);
        let tc = layout.conditioning_frames;
        let zeros = Tensor::zeros((1, c, frames - tc, h, w), DType::F32, &Device::Cpu).unwrap();
        let mut clean = Tensor::cat(&[obs.get("latents").unwrap(), &zeros], 2).unwrap();
        if let Some(f) = layout.proprio_frame {
            let state = obs.get("state").unwrap().reshape((1, layout.proprio_dim)).unwrap();
            clean = layout.inject(&clean, f, &state).unwrap();
        }
        let cond = den.prepare(golden_text, &clean, None).unwrap();
        let eps = noise::replan_noise(SEED, EPISODE, t).standard_normal((b, c, frames, h, w), &Device::Cpu).unwrap();
        let solver = wamachine_cosmos::sampler::solver(&cfg.sampler).unwrap();
        let sample = wamachine_cosmos::sampler::sample(den, &cond, &solver, &eps).unwrap();
        flat(&layout.read_actions(&sample).unwrap())
    }

    fn text() -> Tensor {
        golden("cosmos").tensor("den.in.crossattn_emb").unwrap().clone()
    }

    #[test]
    fn stateful_equals_native_bit_for_bit_when_everything_rejects() {
        let (a, t) = (adapter(), text());
        HARNESS.assert_native_when_everything_rejects(adapter(), profile(&[]), 6, |obs, r| native(&a, &t, obs, r));
    }

    #[test]
    fn the_reported_layer_evaluations_are_the_ones_run() {
        let per_replan = HARNESS.assert_reported_layers_were_run(adapter(), profile(&[]), 16);
        println!("{per_replan:.1} layer evaluations per replan");
    }

    #[test]
    fn layer_evaluations_drop_as_the_profile_predicts() {
        let (report, _) = HARNESS.assert_layer_accounting(adapter(), profile(&[]), 16);
        println!("{:?}", ModeDetails::aggregate(std::slice::from_ref(&report)));
    }

    #[test]
    fn non_finite_values_fall_back_to_native() {
        let faults = [
            Fault {
                replan: 1,
                target: FaultTarget::ModelOutput { branch: 0, track: 0, stage: 3, during: During::Foreground },
            },
            Fault { replan: 2, target: FaultTarget::Direction { branch: 0, track: 0 } },
            Fault { replan: 5, target: FaultTarget::SolverHistory { branch: 0, track: 0 } },
        ];
        let expected =
            [(1, NonFiniteSource::ModelOutput), (3, NonFiniteSource::Direction), (5, NonFiniteSource::SolverHistory)];
        let (a, t) = (adapter(), text());
        let profile = profile(&["rr.force=reject", "or.force=accept", "or.kappa_max=100"]);
        HARNESS.assert_fallbacks(adapter(), profile, 7, &faults, &expected, |obs, r| native(&a, &t, obs, r));
    }
}

mod fastwam {
    use super::*;

    const SEED: u64 = 42;
    const EPISODE: u64 = 1;
    const HARNESS: conformance::Harness = conformance::Harness { seed: SEED, episode: EPISODE };

    /// The golden 4 + 4-block model with the golden text context.
    fn adapter() -> FastWamAdapter {
        let golden = golden("fastwam");
        let cfg = FastWamConfig::from_golden_json(golden.config()).unwrap();
        let path = wamachine_fastwam::verify::checkpoint_file(&golden);
        let model = FastWam::load(&cfg, path, DType::F32, &Device::Cpu).unwrap();
        FastWamAdapter::new(model, [3, 4, 4]).with_text(golden.tensor("in.context_text").unwrap().clone())
    }

    /// `models/fastwam.toml` fitted to the golden 4-block branches and the 8-action chunk:
    /// splits (1, 2, 3, 4); the action shift 2 instead of 10 (10 of 32 executed → 2 of 8).
    fn profile(overrides: &[&str]) -> Profile {
        let fit = [
            "branch.video.split={ q = 1, s = 2, e = 3, L = 4 }",
            "branch.action.split={ q = 1, s = 2, e = 3, L = 4 }",
            "branch.action.track.action.shift=2",
        ];
        super::profile("fastwam", &fit, overrides)
    }

    /// The crate's own native IDM replan (`idm::replan`) of an observation with the noise of
    /// replan `t` (video drawn first, then actions).
    fn native(adapter: &FastWamAdapter, obs: &Observation, t: usize) -> Vec<f32> {
        let spec = adapter.spec();
        let mut noise = noise::replan_noise(SEED, EPISODE, t);
        let video = noise.standard_normal(spec.branches[0].tracks[0].shape.as_slice(), &Device::Cpu).unwrap();
        let action = noise.standard_normal(spec.branches[1].tracks[0].shape.as_slice(), &Device::Cpu).unwrap();
        let context = adapter.context(obs).unwrap();
        let latent = obs.get("latent").unwrap();
        let r = idm::replan(adapter.model(), &context, latent, &video, &action, adapter.precision()).unwrap();
        flat(&r.actions)
    }

    #[test]
    fn stateful_equals_native_bit_for_bit_when_everything_rejects() {
        let a = adapter();
        let report =
            HARNESS.assert_native_when_everything_rejects(adapter(), profile(&[]), 6, |obs, t| native(&a, obs, t));
        // no_tr keeps the native rebinding stage: every rejected prefix ran 6 video calls (the
        // last record also holds the prefix nobody consumed).
        for r in &report.records[1..] {
            let extra = if r.unconsumed_prefix { 6 } else { 0 };
            let counts = (r.branches[0].anticipatory_steps, r.branches[0].steps, r.branches[1].steps);
            assert_eq!(counts, (6 + extra, 16 + extra, 10));
        }
    }

    #[test]
    fn the_reported_layer_evaluations_are_the_ones_run() {
        let per_replan = HARNESS.assert_reported_layers_were_run(adapter(), profile(&[]), 16);
        println!("{per_replan:.1} layer evaluations per replan");
    }

    #[test]
    fn layer_evaluations_drop_as_the_profile_predicts() {
        let (report, _) = HARNESS.assert_layer_accounting(adapter(), profile(&[]), 16);
        println!("{:?}", ModeDetails::aggregate(std::slice::from_ref(&report)));
    }

    #[test]
    fn non_finite_values_fall_back_to_native() {
        let faults = [
            Fault {
                replan: 1,
                target: FaultTarget::ModelOutput { branch: 1, track: 0, stage: 7, during: During::Foreground },
            },
            Fault { replan: 2, target: FaultTarget::Endpoint { branch: 1, track: 0 } },
            Fault { replan: 5, target: FaultTarget::MiddleResidual { branch: 0, during: During::Prefix } },
        ];
        let expected =
            [(1, NonFiniteSource::ModelOutput), (3, NonFiniteSource::Endpoint), (5, NonFiniteSource::MiddleResidual)];
        let a = adapter();
        let profile = profile(&["rr.force=reject", "or.force=accept", "or.kappa_max=100"]);
        HARNESS.assert_fallbacks(adapter(), profile, 7, &faults, &expected, |obs, t| native(&a, obs, t));
    }
}

mod motus {
    use super::*;

    const SEED: u64 = 7;
    const EPISODE: u64 = 4;
    const HARNESS: conformance::Harness = conformance::Harness { seed: SEED, episode: EPISODE };
    const LATENT_FRAMES: usize = 3;

    /// The golden 4-group model, its text context, latent 3 × 4 × 6, 17 und tokens.
    fn adapter() -> MotusAdapter {
        let golden = golden("motus");
        let cfg = MotusConfig::from_golden_json(golden.config()).unwrap();
        let files = wamachine_motus::verify::CHECKPOINT_FILES;
        let path = files.iter().map(|f| golden.dir().join(f)).find(|p| p.exists()).unwrap();
        let model = wamachine_motus::load(&cfg, &path, DType::F32, &Device::Cpu).unwrap();
        let (_, _, f, h, w) = golden.tensor("in.video_latent").unwrap().dims5().unwrap();
        assert_eq!(f, LATENT_FRAMES);
        let l_u = golden.tensor("vlm.last_hidden").unwrap().dim(1).unwrap();
        let adapter = MotusAdapter::new(model, (f, h, w), l_u, [3, 4, 6]);
        adapter.with_instruction("", golden.tensor("in.t5_emb").unwrap()).unwrap()
    }

    /// `models/motus.toml` fitted to the golden 4-group model: split (1, 2, 3, 4).
    fn profile(overrides: &[&str]) -> Profile {
        super::profile("motus", &["branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }"], overrides)
    }

    /// The crate's own native replan (`MotusSolver::run`, official solver settings) of an
    /// observation with the noise of replan `t` (video drawn first, then actions).
    fn native(adapter: &MotusAdapter, obs: &Observation, t: usize) -> Vec<f32> {
        let spec = adapter.spec();
        let mut noise = noise::replan_noise(SEED, EPISODE, t);
        let video = noise.standard_normal(spec.branches[0].tracks[0].shape.as_slice(), &Device::Cpu).unwrap();
        let action = noise.standard_normal(spec.branches[0].tracks[1].shape.as_slice(), &Device::Cpu).unwrap();
        let vlm = VlmFeatures::new(obs.get("vlm").unwrap().clone()).unwrap();
        let state = obs.get("state").unwrap().unsqueeze(0).unwrap();
        let text = adapter.text().unwrap().clone();
        let latent = obs.get("latent").unwrap();
        let cond = adapter.model().condition(&vlm, text, &state, latent, LATENT_FRAMES).unwrap();
        let solver = MotusSolver::new(adapter.flow(), &cond).unwrap();
        let end = solver.run(adapter.model(), &cond, solver.start(&video, &action, 0).unwrap(), |_, _| {}).unwrap();
        let (_, actions) = solver.sample(&end).unwrap();
        flat(&actions)
    }

    #[test]
    fn stateful_equals_native_bit_for_bit_when_everything_rejects() {
        // RR runs only on the prefix path here: the gates ran inside the (rejected) prefixes.
        let a = adapter();
        HARNESS.assert_native_when_everything_rejects(adapter(), profile(&[]), 6, |obs, t| native(&a, obs, t));
    }

    #[test]
    fn the_reported_layer_evaluations_are_the_ones_run() {
        let per_replan = HARNESS.assert_reported_layers_were_run(adapter(), profile(&[]), 16);
        println!("{per_replan:.1} layer evaluations per replan");
    }

    #[test]
    fn layer_evaluations_drop_as_the_profile_predicts() {
        let (report, _) = HARNESS.assert_layer_accounting(adapter(), profile(&[]), 16);
        // Each RR decision carries one gate per stream.
        let gated = report.trace.iter().find_map(|e| match &e.kind {
            TraceKind::Decision(Decision::Residual { decision, .. }) if !decision.streams().is_empty() => {
                Some(decision.streams().iter().map(|g| g.stream).collect::<Vec<_>>())
            }
            _ => None,
        });
        use wamachine_core::Stream;
        assert_eq!(gated, Some(vec![Stream::Video, Stream::Action, Stream::Und]));
        println!("{:?}", ModeDetails::aggregate(std::slice::from_ref(&report)));
    }

    #[test]
    fn non_finite_values_fall_back_to_native() {
        // κ_max = 1 with forced accepts: 1 falls back (corrupt p_a in its prefix), 2 accepts,
        // 3 is a forced refresh whose TR init finds the corrupt x̄, 4 accepts, 5 is forced, 6
        // accepts a prefix whose retained action latent is corrupt.
        let faults = [
            Fault { replan: 1, target: FaultTarget::ProbeResidual { branch: 0, during: During::Prefix } },
            Fault { replan: 2, target: FaultTarget::Endpoint { branch: 0, track: 1 } },
            Fault { replan: 6, target: FaultTarget::SolverHistory { branch: 0, track: 1 } },
        ];
        let expected =
            [(1, NonFiniteSource::ProbeResidual), (3, NonFiniteSource::Endpoint), (6, NonFiniteSource::SolverHistory)];
        let a = adapter();
        let profile = profile(&["rr.force=reject", "or.force=accept"]);
        HARNESS.assert_fallbacks(adapter(), profile, 8, &faults, &expected, |obs, t| native(&a, obs, t));
    }
}
