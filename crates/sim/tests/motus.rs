//! The reacher Motus model end to end at a shallow depth: training lowers both losses, a saved
//! folder loads strictly with the same outputs, the training pass is the inference forward, its
//! backprop matches finite differences, the folder runs closed-loop episodes on the road in
//! native and stateful modes, and bad input is refused with a clear error.

mod common;

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use candle_core::{Device, Tensor};
use wamachine_core::SplitDit;
use wamachine_motus::{Motus, MotusInput, VlmFeatures};
use wamachine_policy::dct::{DctImageCode, LatentStats};
use wamachine_policy::{Image, MotusAdapter, MotusDct, Policy, RawObservation};
use wamachine_sim::clip_training::{LossPoint, StepDraw};
use wamachine_sim::clips::ClipBatch;
use wamachine_sim::motus::train::{batch_features, Trainable, POS_EMBEDDING};
use wamachine_sim::motus::{profile_toml, train, MotusFile, MotusModel, MotusSpec, TrainConfig};
use wamachine_sim::training::with_json_overrides;
use wamachine_sim::{Goal, ModelFolder, TaskConfig};
use wamachine_stateful::Profile;

fn shallow(groups: usize) -> MotusSpec {
    MotusSpec { num_layers: groups, ..MotusSpec::shipped() }
}

fn quick(steps: usize) -> TrainConfig {
    common::quick(TrainConfig::shipped(), 30, steps)
}

/// One 4-group model trained for 40 steps, saved as a model folder with its profile (shared by
/// the tests that need a trained folder): the folder, the trained model and its loss curve.
fn trained() -> &'static (PathBuf, Trainable, Vec<LossPoint>) {
    static TRAINED: OnceLock<(PathBuf, Trainable, Vec<LossPoint>)> = OnceLock::new();
    TRAINED.get_or_init(|| {
        let task = TaskConfig::reacher();
        let spec = shallow(4);
        let (model, report) = train(&task, &spec, &quick(40), &Device::Cpu, |_| ()).unwrap();
        let dir = common::save_folder("motus-trained", &task, &spec, &model.varmap, &report);
        (dir, model, report.run.curve)
    })
}

/// A copy of the trained folder to alter.
fn copy_of_trained(name: &str) -> PathBuf {
    let (dir, _, _) = trained();
    let copy = common::scratch(&format!("motus-{name}"));
    for f in ["config.json", "weights.safetensors", "motus.toml"] {
        std::fs::copy(dir.join(f), copy.join(f)).unwrap();
    }
    copy
}

#[test]
fn training_lowers_both_losses_and_the_folder_round_trips() {
    let (dir, trained, curve) = trained();
    let (first, last) = (&curve[0], curve.last().unwrap());
    assert_eq!((curve.len(), last.step), (4, 40));
    assert!(last.action < 0.8 * first.action, "action loss {} → {}", first.action, last.action);
    assert!(last.video < first.video, "video loss {} → {}", first.video, last.video);
    // the fixed positional table was not trained
    let pos = |m: &Trainable| m.varmap.data().lock().unwrap()[POS_EMBEDDING].as_tensor().clone();
    let fresh = Trainable::new(&shallow(4).motus_config(), &Device::Cpu, 1).unwrap();
    assert_eq!(max_diff(&pos(trained), &pos(&fresh)), 0.0);

    // strict load: the same velocities as the trained model on the same input
    let loaded = MotusModel::load(dir, &Device::Cpu).unwrap();
    let input = random_input(loaded.model().config());
    let (a, b) = (velocities(&trained.model, &input), velocities(loaded.model(), &input));
    assert!(a.iter().any(|v| *v != 0.0), "a trained head is not zero");
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(diff < 1e-5, "the loaded model differs from the trained one by {diff}");

    // a weights file of another depth is refused, naming the missing and the unexpected keys
    for (groups, key) in [(5, "blocks.4"), (3, "blocks.3")] {
        let copy = copy_of_trained(&format!("depth{groups}"));
        let mut file = MotusFile::read(&copy).unwrap();
        file.motus.num_layers = groups;
        std::fs::write(copy.join("config.json"), serde_json::to_string(&file).unwrap()).unwrap();
        let err = MotusModel::load(&copy, &Device::Cpu).err().expect("a key mismatch").to_string();
        assert!(err.contains(key), "{groups} groups: {err}");
        let _ = std::fs::remove_dir_all(&copy);
    }
}

/// One random network input of the 4-group model: latent, action latent, VLM features, text,
/// state.
fn random_input(cfg: &wamachine_motus::Config) -> [Tensor; 5] {
    let d = &Device::Cpu;
    let (t, h, w) = shallow(4).clip_layout().latent_grid(&TaskConfig::reacher());
    [
        Tensor::randn(0f32, 1.0, (1, cfg.video.in_dim, t, h, w), d).unwrap(),
        Tensor::randn(0f32, 1.0, (1, cfg.action.num_actions, cfg.action.action_dim), d).unwrap(),
        Tensor::randn(0f32, 1.0, (1, 10, cfg.und.vlm_dim), d).unwrap(),
        Tensor::randn(0f32, 1.0, (1, cfg.video.text_len, cfg.video.text_dim), d).unwrap(),
        Tensor::randn(0f32, 0.5, (1, cfg.action.state_dim), d).unwrap(),
    ]
}

/// The flattened video and action velocities of `model` on `input` ([`random_input`]).
fn velocities(model: &Motus, input: &[Tensor; 5]) -> Vec<f32> {
    let [latent, action, vlm, text, state] = input;
    let frames = latent.dim(2).unwrap();
    let vlm = VlmFeatures::new(vlm.clone()).unwrap();
    let text = Arc::new(model.text_context(text).unwrap());
    let cond = model.condition(&vlm, text, state, &latent.narrow(2, 0, 1).unwrap(), frames).unwrap();
    let input = MotusInput { video: latent.clone(), action: action.clone(), t_video: 500.0, t_action: 300.0 };
    let out = model.forward(&input, &cond).unwrap();
    let flat = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    [flat(&out.video), flat(&out.action)].concat()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn the_folder_runs_closed_loop_in_native_and_stateful_modes() {
    let (dir, _, _) = trained();
    let model = MotusModel::load(dir, &Device::Cpu).unwrap();
    let paths = common::stateful_paths(&model, &Profile::from_file(dir.join("motus.toml")).unwrap());
    // OR: an anticipatory prefix under ψ (the predicted frame at step 8) before the second replan
    assert!(common::prefixed(&paths[1]), "{paths:?}");
}

#[test]
fn the_training_pass_is_the_inference_forward_per_sample() {
    // Random weights, two samples at different σ: the batched training pass (per-sample time
    // rows) gives the losses of the inference forward (one t per call, frame 0 the clean
    // latent) sample by sample.
    let task = TaskConfig::reacher();
    let spec = shallow(2);
    let t = randomized(&spec, 3);
    let (batch, eps_video, eps_action) = random_batch(&spec, &task);
    let vlm = spec.latent_vlm(&task, &Device::Cpu).unwrap();
    let features = batch_features(&vlm, &batch).unwrap();
    let (sv, sa) = ([0.3, 0.9], [0.6, 0.05]);
    let draw = StepDraw::from_parts(batch.clone(), &sv, &sa, eps_video.clone(), eps_action.clone()).unwrap();
    let merged = t.losses(&draw, &features).unwrap();

    let m = &t.model;
    let scalar = |x: Tensor| x.to_scalar::<f32>().unwrap() as f64;
    let (mut video, mut action) = (0.0, 0.0);
    for i in 0..2 {
        let one = |x: &Tensor| x.narrow(0, i, 1).unwrap();
        let (x0, e, a0, ea) = (one(&batch.video), one(&eps_video), one(&batch.actions), one(&eps_action));
        let frames = x0.dim(2).unwrap();
        let c0 = x0.narrow(2, 0, 1).unwrap();
        let vlm = VlmFeatures::new(vlm.features(&one(&batch.text), &c0).unwrap()).unwrap();
        let text = Arc::new(m.text_context(&one(&batch.text)).unwrap());
        let cond = m.condition(&vlm, text, &one(&batch.proprio), &c0, frames).unwrap();
        let noisy = ((&x0 * (1.0 - sv[i])).unwrap() + (&e * sv[i]).unwrap()).unwrap();
        let noisy = Tensor::cat(&[&c0, &noisy.narrow(2, 1, frames - 1).unwrap()], 2).unwrap();
        let noisy_a = ((&a0 * (1.0 - sa[i])).unwrap() + (&ea * sa[i]).unwrap()).unwrap();
        let input = MotusInput { video: noisy, action: noisy_a, t_video: 1000.0 * sv[i], t_action: 1000.0 * sa[i] };
        let out = m.forward(&input, &cond).unwrap();
        // the official loss: frame 0 zeroed in prediction and target, the mean over every entry
        let err = (out.video - (&e - &x0).unwrap()).unwrap().narrow(2, 1, frames - 1).unwrap();
        video += scalar(err.sqr().unwrap().sum_all().unwrap()) / x0.elem_count() as f64 / 2.0;
        action += scalar((out.action - (&ea - &a0).unwrap()).unwrap().sqr().unwrap().mean_all().unwrap()) / 2.0;
    }
    common::same_losses(merged, video, action);
}

#[test]
fn backprop_matches_finite_differences() {
    // A tensor of every kind of the three experts (embeddings, one group's blocks, the heads,
    // the und adapter): the gradient of the training loss at its largest coordinate against
    // central finite differences (2 groups, random weights, two samples at different σ).
    let task = TaskConfig::reacher();
    let spec = shallow(2);
    let t = randomized(&spec, 5);
    let (batch, eps_video, eps_action) = random_batch(&spec, &task);
    let features = batch_features(&spec.latent_vlm(&task, &Device::Cpu).unwrap(), &batch).unwrap();
    let draw = StepDraw::from_parts(batch, &[0.3, 0.8], &[0.6, 0.2], eps_video, eps_action).unwrap();
    let loss = || {
        let l = t.losses(&draw, &features).unwrap();
        (l.video + l.action).unwrap()
    };
    // the O(1) loss the tolerance of the check is set for
    assert!(loss().to_scalar::<f32>().unwrap() < 20.0);
    let checked = [
        "video_model.wan_model.patch_embedding.weight",
        "video_model.wan_model.text_embedding.0.weight",
        "video_model.wan_model.time_projection.1.weight",
        "video_model.wan_model.blocks.0.modulation",
        "video_model.wan_model.blocks.0.self_attn.k.weight",
        "video_model.wan_model.blocks.0.self_attn.norm_q.weight",
        "video_model.wan_model.blocks.0.cross_attn.v.weight",
        "video_model.wan_model.blocks.0.norm3.bias",
        "video_model.wan_model.blocks.1.ffn.2.weight",
        "video_model.wan_model.head.head.weight",
        "action_expert.registers",
        "action_expert.input_encoder.state_encoder.0.weight",
        "action_expert.input_encoder.action_encoder.4.bias",
        "action_expert.time_embedding.2.weight",
        "action_expert.blocks.0.wan_action_qkv",
        "action_expert.blocks.1.wan_action_o.weight",
        "action_expert.blocks.0.modulation",
        "action_expert.decoder.action_head.0.weight",
        "und_expert.vlm_adapter.0.weight",
        "und_expert.blocks.0.wan_und_qkv",
        "und_expert.blocks.0.wan_und_norm_k.weight",
        "und_expert.blocks.0.ffn.0.weight",
    ];
    let data = t.varmap.data().lock().unwrap().clone();
    let vars: Vec<(String, candle_core::Var)> =
        checked.iter().map(|n| (n.to_string(), data.get(*n).unwrap_or_else(|| panic!("no key {n}")).clone())).collect();
    assert_eq!(common::check_gradients(&vars, loss), checked.len());
}

#[test]
fn bad_input_is_refused_with_a_clear_error() {
    let task = TaskConfig::reacher();
    // recipes and specs
    for (bad, field) in [
        (TrainConfig { train_shift: f64::NAN, ..quick(1) }, "train_shift NaN"),
        (TrainConfig { action_weight: -1.0, ..quick(1) }, "action_weight -1"),
        (TrainConfig { train_timesteps: 0, ..quick(1) }, "train_timesteps"),
    ] {
        let err = train(&task, &shallow(2), &bad, &Device::Cpu, |_| ()).err().unwrap().to_string();
        assert!(err.contains(field), "{err}");
    }
    let err = train(&task, &MotusSpec { num_heads: 5, ..shallow(2) }, &quick(1), &Device::Cpu, |_| ())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("video.num_heads"), "{err}");
    assert!(profile_toml(&shallow(3), &task).unwrap_err().contains("at least 4 layer groups"));
    for (json, word) in
        [(r#"{"num_layer": 3}"#, "num_layer"), (r#"{"num_layers": "3"}"#, "invalid type"), ("{", "not JSON")]
    {
        let err = with_json_overrides(MotusSpec::shipped(), Some(json), "--spec").unwrap_err();
        assert!(err.starts_with("--spec: ") && err.contains(word), "{json}: {err}");
    }

    // a batch of the wrong shape names the bad latent
    let spec = shallow(2);
    let t = randomized(&spec, 7);
    let (batch, eps_video, eps_action) = random_batch(&spec, &task);
    let features = batch_features(&spec.latent_vlm(&task, &Device::Cpu).unwrap(), &batch).unwrap();
    let short = ClipBatch { actions: batch.actions.narrow(1, 0, 8).unwrap(), ..batch };
    let eps_short = eps_action.narrow(1, 0, 8).unwrap();
    let draw = StepDraw::from_parts(short, &[0.5, 0.5], &[0.5, 0.5], eps_video, eps_short).unwrap();
    let err = t.losses(&draw, &features).err().unwrap().to_string();
    assert!(err.contains("action latent is [2, 8, 2]"), "{err}");

    // folders: a missing or malformed config.json is named
    common::refuses_bad_folders("motus-bad", |dir| MotusModel::load(dir, &Device::Cpu).err());

    // the road: a NaN state and a missing camera are named
    let (dir, _, _) = trained();
    let model = MotusModel::load(dir, &Device::Cpu).unwrap();
    let mut policy = model.policy(Profile::from_file(dir.join("motus.toml")).unwrap(), 1).unwrap();
    policy.reset(Goal::Red.instruction()).unwrap();
    let frame = Image::filled(32, 32, 3, 0.5);
    let nan = RawObservation::new(vec![0.0, f64::NAN, 0.0, 0.0])
        .with_camera("primary", frame.clone())
        .with_camera("wrist", frame.clone());
    let err = policy.act(&nan).err().unwrap().to_string();
    assert!(err.contains("entry 1 is NaN"), "{err}");
    let one_camera = RawObservation::new(vec![0.0; 4]).with_camera("primary", frame);
    let err = policy.act(&one_camera).err().unwrap().to_string();
    assert!(err.contains("wrist"), "{err}");
    let err = policy.reset("fly to the moon").err().unwrap().to_string();
    assert!(err.contains("fly to the moon"), "{err}");
    // a DCT code of another latent grid does not fit the model's video track
    let code = DctImageCode::new(4, 2, 32, LatentStats::identity(18)).unwrap();
    let dct = MotusDct { code: Arc::new(code), vlm: Arc::new(model.vlm().clone()), replan_steps: 8, video_ratio: 4 };
    let (f, h, w) = shallow(4).clip_layout().latent_grid(&task);
    let err = MotusAdapter::new(model.model().clone(), (f, h, w), 10, [3, 32, 32]).with_dct(dct).err().unwrap();
    assert!(err.to_string().contains("18 × 8 × 16 latents, the DiT expects 18 × 4 × 8"), "{err}");
}

/// A model of `spec` with random weights everywhere (the official init leaves the heads at 0).
fn randomized(spec: &MotusSpec, seed: u64) -> Trainable {
    let d = &Device::Cpu;
    let t = Trainable::new(&spec.motus_config(), d, seed).unwrap();
    for (name, v) in t.varmap.data().lock().unwrap().iter() {
        let (base, scale) = if name.contains("norm") && name.ends_with(".weight") { (1.0, 0.3) } else { (0.0, 0.1) };
        if name != POS_EMBEDDING {
            v.set(&(Tensor::randn(0f32, scale, v.dims(), d).unwrap() + base).unwrap()).unwrap();
        }
    }
    t
}

/// Two random clips of `spec`'s sizes and their noise: (batch, ε of the video, ε of the actions).
fn random_batch(spec: &MotusSpec, task: &TaskConfig) -> (ClipBatch, Tensor, Tensor) {
    let (cfg, d) = (spec.motus_config(), &Device::Cpu);
    let (t, h, w) = spec.clip_layout().latent_grid(task);
    let video_shape = (2, cfg.video.in_dim, t, h, w);
    let batch = ClipBatch {
        video: Tensor::randn(0f32, 1.0, video_shape, d).unwrap(),
        text: Tensor::randn(0f32, 1.0, (2, cfg.video.text_len, cfg.video.text_dim), d).unwrap(),
        proprio: Tensor::randn(0f32, 0.5, (2, cfg.action.state_dim), d).unwrap(),
        actions: Tensor::randn(0f32, 0.5, (2, cfg.action.num_actions, cfg.action.action_dim), d).unwrap(),
    };
    let eps_video = Tensor::randn(0f32, 1.0, video_shape, d).unwrap();
    let eps_action = Tensor::randn(0f32, 1.0, batch.actions.dims(), d).unwrap();
    (batch, eps_video, eps_action)
}
