//! A trained model on the road, on the task as environment: with every mechanism rejecting the
//! road reproduces the Cosmos crate's native sampler exactly (the DCT condition built by hand),
//! and ψ maps a final sample to the observation it predicts.

use candle_core::{DType, Device, Tensor};
use wamachine_policy::dct::LatentStats;
use wamachine_policy::{
    run_episode, ActionChunk, Adapter, EnvStep, Environment, EpisodeStart, InstructionEncoder, Policy, RawObservation,
};
use wamachine_sim::demo::{demonstrate, DemoConfig};
use wamachine_sim::tiny::train::{training_target, Trainable};
use wamachine_sim::tiny::{GoalText, ModelFile, TinyModel, TinySpec};
use wamachine_sim::{raw_observation, EpisodeSpec, Expert, SimEnv, Split, TaskConfig, World};
use wamachine_stateful::{BranchSample, Profile, WamModel};

const PROFILE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/tiny/tiny.toml");
/// BAC's schedule of the 4-block model the tests build (the shipped profile's is for 8 blocks).
const FOUR_LAYER_BAC: &str = "baselines.bac.branch.joint.schedule=[[0, 3, 4], [0, 3, 4], [0, 3, 4], [0, 3, 4]]";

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
    (task, TinyModel::new(t.denoiser.clone(), file).unwrap())
}

/// The environment, recording every chunk it executes.
struct Recording {
    env: SimEnv,
    executed: Vec<Vec<f32>>,
}

impl Environment for Recording {
    fn reset(&mut self, episode: u64) -> wamachine_policy::Result<EpisodeStart> {
        self.executed.clear();
        self.env.reset(episode)
    }

    fn execute(&mut self, actions: &ActionChunk) -> wamachine_policy::Result<EnvStep> {
        self.executed.push(actions.values.clone());
        self.env.execute(actions)
    }
}

/// The Cosmos crate's native replan of a task observation (`sampler::sample`, the condition
/// built from the DCT code by hand) with the noise of replan `t`.
fn native(model: &TinyModel, world: &World, episode: u64, t: usize) -> Vec<f32> {
    let den = model.denoiser();
    let (codec, layout) = (model.codec(), den.layout());
    let obs = world.observe();
    let code = |f: &wamachine_sim::Frame| codec.encode_image(&f.to_image());
    let buf = codec.conditioning(&obs.proprio, &code(&obs.wrist), &code(&obs.image));
    let mut clean = Tensor::from_vec(buf, codec.shape(1), &Device::Cpu).unwrap();
    let state = Tensor::from_slice(&obs.proprio, (1, obs.proprio.len()), &Device::Cpu).unwrap();
    clean = layout.inject(&clean, layout.proprio_frame.unwrap(), &state).unwrap();
    let text = GoalText::new(Device::Cpu).embed(obs.goal.instruction()).unwrap();
    let cond = den.prepare(&text, &clean, None).unwrap();
    let eps = wamachine_stateful::noise::replan_noise(195, episode, t).standard_normal(codec.shape(1), &Device::Cpu);
    let solver = wamachine_cosmos::sampler::solver(&den.dit().config().sampler).unwrap();
    let sample = wamachine_cosmos::sampler::sample(den, &cond, &solver, &eps.unwrap()).unwrap();
    layout.read_actions(&sample).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn all_rejecting_road_equals_the_native_sampler() {
    let (task, model) = small();
    let mut profile = Profile::from_file(PROFILE).unwrap();
    profile
        .apply_overrides([
            "branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }",
            FOUR_LAYER_BAC,
            "mechanisms.tr=false",
            "or.force=reject",
            "rr.force=reject",
        ])
        .unwrap();
    let mut policy = model.policy(profile, 195).unwrap();
    let mut env = Recording { env: SimEnv::new(task.clone(), Split::Heldout, 0), executed: Vec::new() };
    for episode in 0..2u64 {
        let report = run_episode(&mut policy, &mut env, episode, 4, &mut |_| ()).unwrap();
        assert!(report.records.iter().skip(1).all(|r| r.prefix_started), "prefixes ran (and were rejected)");
        // the same replans with the crate's own native sampler, replaying the executed actions
        let mut world = World::new(&task, env.env.spec(episode)).unwrap();
        assert!(!env.executed.is_empty());
        for (t, got) in env.executed.iter().enumerate() {
            assert_eq!(got, &native(&model, &world, episode, t), "episode {episode}, replan {t}");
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
    let x0 = Tensor::from_vec(training_target(codec, s), codec.shape(1), &Device::Cpu).unwrap();
    let instruction = s.spec.goal.instruction();
    let text = GoalText::new(Device::Cpu).embed(instruction).unwrap();
    let adapter = model.adapter().unwrap().with_instruction(instruction, &text).unwrap();
    let current = adapter.preprocess(&raw_observation(&s.observation), 1).unwrap();
    let cond = adapter.condition(&current).unwrap();
    let predicted = adapter.forecast(&[BranchSample { tracks: vec![x0] }], &cond, &current).unwrap().unwrap();
    let real = adapter.preprocess(&raw_observation(&s.future), 2).unwrap();
    assert_eq!(predicted.index, 2);
    let v = |o: &wamachine_stateful::Observation, f: &str| {
        o.get(f).unwrap().to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    // the predicted conditioning latents are the code of the future frames
    let f = &s.future;
    let code = |fr: &wamachine_sim::Frame| codec.encode_image(&fr.to_image());
    let want =
        codec.conditioning_latents(codec.conditioning(&f.proprio, &code(&f.wrist), &code(&f.image)), &Device::Cpu);
    let (pl, rl) = (v(&predicted, "latents"), want.unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap());
    assert!(pl.iter().zip(&rl).all(|(a, b)| (a - b).abs() < 1e-5), "predicted conditioning latents differ");
    // the state is read back by averaging its tiles (float rounding only)
    assert!(v(&predicted, "state").iter().zip(v(&real, "state")).all(|(a, b)| (a - b).abs() < 1e-5));
    // every field of the real observation has a prediction (the OR score needs them all)
    for (name, r) in real.fields() {
        assert_eq!(predicted.get(name).unwrap().dims(), r.dims(), "ψ of `{name}`");
    }
    // the policy acts on the raw observation: one chunk of the task's length
    let mut profile = Profile::from_file(PROFILE).unwrap();
    profile.apply_overrides(["branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }", FOUR_LAYER_BAC]).unwrap();
    let mut policy = model.policy(profile, 195).unwrap();
    policy.reset(instruction).unwrap();
    let chunk = policy.act(&raw_observation(&s.observation)).unwrap();
    assert_eq!(chunk.actions.shape, vec![task.chunk, 2]);
    let raw: RawObservation = raw_observation(&s.observation);
    assert_eq!(raw.cameras().count(), 2);
}
