//! The tiny model under the stateful runtime, on the task as observation source: the runtime
//! reproduces the native sampler exactly when every mechanism rejects, and ψ maps a final
//! sample to the observation it predicts.

use candle_core::{Device, Tensor};
use wamachine_sim::demo::{demonstrate, DemoConfig};
use wamachine_sim::source::{FIELD_LATENTS, FIELD_STATE};
use wamachine_sim::tiny::latent::LatentStats;
use wamachine_sim::tiny::policy::ModelFile;
use wamachine_sim::tiny::train::Trainable;
use wamachine_sim::tiny::{TinyModel, TinyPolicy, TinySpec};
use wamachine_sim::{EpisodeSpec, Expert, Policy, SimSource, Split, TaskConfig, World};
use wamachine_stateful::{
    run_episode, BranchSample, Engine, EpisodeConfig, Execution, Forecast, Profile, Recording, WamModel,
};

const PROFILE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/tiny/tiny.toml");

fn small() -> (TaskConfig, TinyModel) {
    let task = TaskConfig::reacher();
    let tiny = TinySpec {
        block: 8,
        dct_max_order: 2,
        model_channels: 48,
        num_blocks: 4,
        num_heads: 2,
        adaln_lora_dim: 8,
        mlp_ratio: 2.0,
    };
    let cfg = tiny.cosmos_config(&task);
    // Random weights everywhere (not the identity-at-init adaLN-Zero), so every block matters.
    let t = Trainable::new(&cfg, &Device::Cpu, 4).unwrap();
    for (name, v) in t.varmap.data().lock().unwrap().iter() {
        if !name.ends_with("norm.weight") {
            let r = Tensor::randn(0f32, 0.1, v.dims(), &Device::Cpu).unwrap();
            v.set(&r).unwrap();
        }
    }
    let file = ModelFile { task: task.clone(), tiny, stats: LatentStats::identity(cfg.in_channels) };
    (task, TinyModel::new(t.denoiser.clone(), file))
}

#[test]
fn all_rejecting_runtime_equals_the_native_sampler() {
    let (task, model) = small();
    let mut profile = Profile::from_file(PROFILE).unwrap();
    profile
        .apply_overrides([
            "branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }",
            "mechanisms.tr=false",
            "or.force=reject",
            "rr.force=reject",
        ])
        .unwrap();
    for episode in 0..2u64 {
        let mut source = Recording::new(
            SimSource::new(task.clone(), Split::Heldout, 0, Device::Cpu).with_codec(model.codec().clone()),
        );
        let spec = source.source.spec(episode);
        let engine = Engine::new(model.policy(spec.goal).unwrap(), profile.clone()).unwrap();
        let config = EpisodeConfig {
            episode,
            seed: 195,
            execution: Execution::Synchronous,
            forecast: Forecast::Model,
            compare_native: false,
            max_replans: 4,
        };
        let (_, report) = run_episode(engine, &mut source, config).unwrap();
        assert!(report.records.iter().skip(1).all(|r| r.prefix_started), "prefixes ran (and were rejected)");
        // The same replans with the crate's own native sampler (TinyPolicy, the codec's
        // latents, no runtime code) and the runtime's noise, replaying the executed actions.
        let native = TinyPolicy::new(model.denoiser().clone(), model.file()).unwrap();
        let mut world = World::new(&task, spec).unwrap();
        assert!(!source.executed.is_empty());
        for (t, got) in source.executed.iter().enumerate() {
            let eps = wamachine_stateful::noise::replan_noise(195, episode, t)
                .standard_normal(native.codec().shape(1), &Device::Cpu)
                .unwrap();
            let sample = native.sample(&world.observe(), &eps).unwrap();
            let want: Vec<f32> =
                native.denoiser().layout().read_actions(&sample).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(got, &want, "episode {episode}, replan {t}");
            for a in got.chunks(2).take(task.chunk) {
                if world.step([a[0], a[1]]).done {
                    break;
                }
            }
        }
    }
}

#[test]
fn forecast_of_a_training_target_is_the_future_observation() {
    let (task, model) = small();
    let (samples, _) =
        demonstrate(&task, &DemoConfig::default(), EpisodeSpec::of(Split::Train, 7), &mut Expert::default()).unwrap();
    let s = &samples[1];
    let codec = model.codec();
    let x0 = Tensor::from_vec(codec.training_target(s), codec.shape(1), &Device::Cpu).unwrap();
    let policy = model.policy(s.spec.goal).unwrap();
    let current = wamachine_sim::source::to_runtime(&s.observation, 1, &Device::Cpu, Some(codec)).unwrap();
    let cond = policy.condition(&current).unwrap();
    let predicted = policy.forecast(&[BranchSample { tracks: vec![x0] }], &cond, &current).unwrap().unwrap();
    let real = wamachine_sim::source::to_runtime(&s.future, 2, &Device::Cpu, Some(codec)).unwrap();
    assert_eq!(predicted.index, 2);
    let v = |o: &wamachine_stateful::Observation, f: &str| {
        o.get(f).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let (pl, rl) = (v(&predicted, FIELD_LATENTS), v(&real, FIELD_LATENTS));
    assert!(pl.iter().zip(&rl).all(|(a, b)| (a - b).abs() < 1e-5), "predicted conditioning latents differ");
    // The state is read back by averaging its tiles (float rounding only).
    assert!(v(&predicted, FIELD_STATE).iter().zip(v(&real, FIELD_STATE)).all(|(a, b)| (a - b).abs() < 1e-5));
    // Every field of the real observation has a prediction (the OR score needs them all).
    for (name, _) in real.fields() {
        assert!(predicted.get(name).is_ok(), "ψ misses `{name}`");
    }
    // And the direct policy path agrees with itself on this observation (smoke test).
    let mut p = TinyPolicy::new(model.denoiser().clone(), model.file()).unwrap();
    p.reset(&s.spec);
    let w = World::new(&task, s.spec).unwrap();
    assert_eq!(p.act(&s.observation, &w).unwrap().len(), task.chunk);
}
