//! The reacher Fast-WAM model end to end at a shallow depth: training lowers both losses, a
//! saved folder loads strictly with the same outputs, the folder runs closed-loop episodes on
//! the road in native and stateful modes, and bad input is refused with a clear error.

mod common;

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use wamachine_core::SplitDit;
use wamachine_fastwam::StepInput;
use wamachine_sim::clip_training::{LossPoint, StepDraw};
use wamachine_sim::clips::ClipBatch;
use wamachine_sim::fastwam::train::Trainable;
use wamachine_sim::fastwam::{profile_toml, train, FastWamFile, FastWamModel, FastWamSpec, TrainConfig};
use wamachine_sim::{ModelFolder, TaskConfig};
use wamachine_stateful::Profile;

fn shallow() -> FastWamSpec {
    FastWamSpec { num_layers: 4, ..FastWamSpec::shipped() }
}

fn quick(steps: usize) -> TrainConfig {
    common::quick(TrainConfig::shipped(), 40, steps)
}

/// Trains a shallow model for `steps` and saves it as a model folder with its profile.
fn trained_folder(name: &str, steps: usize) -> (PathBuf, Trainable, Vec<LossPoint>) {
    let task = TaskConfig::reacher();
    let spec = shallow();
    let (model, report) = train(&task, &spec, &quick(steps), &Device::Cpu, |_| ()).unwrap();
    let dir = common::save_folder(&format!("fastwam-{name}"), &task, &spec, &model.varmap, &report);
    (dir, model, report.run.curve)
}

#[test]
fn training_lowers_both_losses_and_the_folder_round_trips() {
    let (dir, trained, curve) = trained_folder("roundtrip", 40);
    let (first, last) = (&curve[0], curve.last().unwrap());
    assert_eq!(last.step, 40);
    assert!(last.action < 0.8 * first.action, "action loss {} → {}", first.action, last.action);
    assert!(last.video < first.video, "video loss {} → {}", first.video, last.video);

    // strict load: the same video velocity as the trained model on the same input
    let loaded = FastWamModel::load(&dir, &Device::Cpu).unwrap();
    let cfg = loaded.model().config().clone();
    let s = &cfg.sizes;
    let d = &Device::Cpu;
    let context = Tensor::randn(0f32, 1.0, (1, s.text_len, cfg.video.text_dim), d).unwrap();
    let proprio = Tensor::randn(0f32, 0.5, (1, cfg.proprio_dim), d).unwrap();
    let latent =
        Tensor::randn(0f32, 1.0, (1, cfg.video.in_dim, s.latent_frames, s.latent_height, s.latent_width), d).unwrap();
    let velocity = |m: &wamachine_fastwam::FastWam| {
        let ctx = m.context(&context, &proprio).unwrap();
        let cond = m.video_condition(&ctx, (s.latent_frames, s.latent_height, s.latent_width)).unwrap();
        let v = m.video().forward(&StepInput { latent: latent.clone(), t: 500.0 }, &cond).unwrap();
        v.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let (a, b) = (velocity(&trained.model), velocity(loaded.model()));
    assert!(a.iter().any(|v| *v != 0.0), "a trained head is not zero");
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(diff < 1e-5, "the loaded model differs from the trained one by {diff}");

    // a weights file of another depth is refused, naming the missing keys
    let mut file = FastWamFile::read(&dir).unwrap();
    file.fastwam.num_layers = 5;
    std::fs::write(dir.join("config.json"), serde_json::to_string(&file).unwrap()).unwrap();
    let err = FastWamModel::load(&dir, d).err().expect("a missing block").to_string();
    assert!(err.contains("blocks.4"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_folder_runs_closed_loop_in_native_and_stateful_modes() {
    let (dir, _, _) = trained_folder("road", 10);
    let model = FastWamModel::load(&dir, &Device::Cpu).unwrap();
    let paths = common::stateful_paths(&model, &Profile::from_file(dir.join("fastwam.toml")).unwrap());
    // OR: an anticipatory prefix under ψ (the predicted frame at step 8) before every later replan
    assert!(paths[1..].iter().all(common::prefixed), "{paths:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_is_refused_with_a_clear_error() {
    let task = TaskConfig::reacher();
    let bad = TrainConfig { train_shift: 0.0, ..quick(1) };
    let err = train(&task, &shallow(), &bad, &Device::Cpu, |_| ()).err().unwrap().to_string();
    assert!(err.contains("train_shift 0"), "{err}");
    let spec = FastWamSpec { head_dim: 16, ..shallow() };
    let err = train(&task, &spec, &quick(1), &Device::Cpu, |_| ()).err().unwrap().to_string();
    assert!(err.contains("head_dim"), "{err}");
    assert!(profile_toml(&FastWamSpec { num_layers: 2, ..shallow() }, &task).is_err());
    common::refuses_bad_folders("fastwam-bad", |dir| FastWamModel::load(dir, &Device::Cpu).err());
}

#[test]
fn the_training_pass_is_the_inference_forward_per_sample() {
    // Random weights (not the adaLN-Zero identity), two samples at different σ: the merged
    // training pass (per-sample time rows, [noisy ; clean] in one video pass) gives the losses
    // of the inference API (one t per forward, the prefill of the clean video) sample by sample.
    let task = TaskConfig::reacher();
    let cfg = shallow().fastwam_config(&task);
    let d = &Device::Cpu;
    let t = Trainable::new(&cfg, d, 3).unwrap();
    for (name, v) in t.varmap.data().lock().unwrap().iter() {
        if !(name.contains("norm") && name.ends_with(".weight")) {
            v.set(&Tensor::randn(0f32, 0.2, v.dims(), d).unwrap()).unwrap();
        }
    }
    let s = &cfg.sizes;
    let (batch, eps_video, eps_action) = random_batch(&cfg, d);
    let (sv, sa) = ([0.3, 0.8], [0.6, 0.1]);
    let draw = StepDraw::from_parts(batch.clone(), &sv, &sa, eps_video.clone(), eps_action.clone()).unwrap();
    let merged = t.losses(&draw).unwrap();

    let m = &t.model;
    let scalar = |x: Tensor| x.to_scalar::<f32>().unwrap() as f64;
    let (mut video, mut action) = (0.0, 0.0);
    for i in 0..2 {
        let one = |x: &Tensor| x.narrow(0, i, 1).unwrap();
        let (x0, e) = (one(&batch.video), one(&eps_video));
        let ctx = m.context(&one(&batch.text), &one(&batch.proprio)).unwrap();
        let cond = m.video_condition(&ctx, (s.latent_frames, s.latent_height, s.latent_width)).unwrap();
        let noisy = ((&x0 * (1.0 - sv[i])).unwrap() + (&e * sv[i]).unwrap()).unwrap();
        let frames = s.latent_frames;
        let noisy = Tensor::cat(&[&x0.narrow(2, 0, 1).unwrap(), &noisy.narrow(2, 1, frames - 1).unwrap()], 2).unwrap();
        let v = m.video().forward(&StepInput { latent: noisy, t: 1000.0 * sv[i] }, &cond).unwrap();
        let err = (v - (&e - &x0).unwrap()).unwrap().narrow(2, 1, frames - 1).unwrap();
        video += scalar(err.sqr().unwrap().mean_all().unwrap()) / 2.0;
        let action_cond = m.action_condition(&ctx, m.prefill(&x0, &cond).unwrap()).unwrap();
        let (a0, ea) = (one(&batch.actions), one(&eps_action));
        let noisy = ((&a0 * (1.0 - sa[i])).unwrap() + (&ea * sa[i]).unwrap()).unwrap();
        let v = m.action().forward(&StepInput { latent: noisy, t: 1000.0 * sa[i] }, &action_cond).unwrap();
        action += scalar((v - (&ea - &a0).unwrap()).unwrap().sqr().unwrap().mean_all().unwrap()) / 2.0;
    }
    common::same_losses(merged, video, action);
}

#[test]
fn backprop_matches_finite_differences() {
    // Every parameter tensor of both experts and the proprio encoder gets the gradient of the
    // training loss: its largest coordinate checked against central finite differences (2 + 2
    // blocks, random weights, two samples at different σ).
    let task = TaskConfig::reacher();
    let cfg = FastWamSpec { num_layers: 2, ..FastWamSpec::shipped() }.fastwam_config(&task);
    let d = &Device::Cpu;
    let t = Trainable::new(&cfg, d, 5).unwrap();
    let mut vars: Vec<(String, candle_core::Var)> = t.varmap.data().lock().unwrap().clone().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, v) in &vars {
        let (base, scale) = if name.contains("norm") && name.ends_with(".weight") { (1.0, 0.3) } else { (0.0, 0.1) };
        v.set(&(Tensor::randn(0f32, scale, v.dims(), d).unwrap() + base).unwrap()).unwrap();
    }
    let (batch, eps_video, eps_action) = random_batch(&cfg, d);
    let draw = StepDraw::from_parts(batch, &[0.3, 0.8], &[0.6, 0.2], eps_video, eps_action).unwrap();
    let loss = || {
        let l = t.losses(&draw).unwrap();
        (l.video + l.action).unwrap()
    };
    // the O(1) loss the tolerance of the check is set for
    assert!(loss().to_scalar::<f32>().unwrap() < 20.0);
    common::check_gradients(&vars, loss);
}

/// Two random clips of `cfg`'s sizes and their noise: (batch, ε of the video, ε of the actions).
fn random_batch(cfg: &wamachine_fastwam::Config, d: &Device) -> (ClipBatch, Tensor, Tensor) {
    let s = &cfg.sizes;
    let video_shape = (2, cfg.video.in_dim, s.latent_frames, s.latent_height, s.latent_width);
    let batch = ClipBatch {
        video: Tensor::randn(0f32, 1.0, video_shape, d).unwrap(),
        text: Tensor::randn(0f32, 1.0, (2, s.text_len, cfg.video.text_dim), d).unwrap(),
        proprio: Tensor::randn(0f32, 0.5, (2, cfg.proprio_dim), d).unwrap(),
        actions: Tensor::randn(0f32, 0.5, (2, s.action_horizon, cfg.action.action_dim), d).unwrap(),
    };
    let eps_video = Tensor::randn(0f32, 1.0, video_shape, d).unwrap();
    let eps_action = Tensor::randn(0f32, 1.0, batch.actions.dims(), d).unwrap();
    (batch, eps_video, eps_action)
}
