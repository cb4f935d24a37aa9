//! What several integration tests share: the finite-difference check of backprop, and the
//! fixtures of the video-and-action models' tests (a scratch folder, a quick recipe, a trained
//! folder, the closed-loop run, the refused folders). Each test crate uses a part of it.
#![allow(dead_code)]

use std::fmt::Display;
use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use wamachine_policy::run_episode;
use wamachine_sim::clip_training::Losses;
use wamachine_sim::tiny::eval::TrainedModel;
use wamachine_sim::trainer::TrainerSpec;
use wamachine_sim::training::{with_json_overrides, Recipe};
use wamachine_sim::{ModelFolder, SimEnv, Split, TaskConfig};
use wamachine_stateful::{Mode, Profile, ReplanPath};

/// Checks backprop against central finite differences: for every variable of `vars`, the
/// coordinate i of its largest gradient g_i (which must not be 0) is moved by ±h,
/// `h = 1e-2·max(|w_i|, 0.3)`, and `fd = (loss(w + h) − loss(w − h)) / 2h` must satisfy
/// `|fd − g_i| ≤ 0.03·|g_i| + 2e-4` (f32 resolves an O(1) loss to ~1e-7, these differences to
/// ~1e-4). The variables are restored; returns how many were checked.
pub fn check_gradients(vars: &[(String, Var)], loss: impl Fn() -> Tensor) -> usize {
    let grads = loss().backward().unwrap();
    for (name, v) in vars {
        let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        let (i, &gi) = g.iter().enumerate().max_by(|a, b| a.1.abs().total_cmp(&b.1.abs())).unwrap();
        assert!(gi.abs() > 0.0, "{name}: all-zero gradient");
        let orig: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
        let h = 1e-2f32 * orig[i].abs().max(0.3);
        let at = |delta: f32| {
            let mut w = orig.clone();
            w[i] += delta;
            v.set(&Tensor::from_vec(w, v.dims(), v.device()).unwrap()).unwrap();
            loss().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
        };
        let fd = (at(h) - at(-h)) / (2.0 * h as f64);
        v.set(&Tensor::from_vec(orig, v.dims(), v.device()).unwrap()).unwrap();
        let err = (fd - gi as f64).abs();
        assert!(err <= 0.03 * (gi as f64).abs() + 2e-4, "{name}[{i}]: backprop {gi}, finite difference {fd}");
    }
    vars.len()
}

/// A fresh folder `wamachine-NAME-PID` under the system temp dir.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("wamachine-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A video-and-action model's `recipe` cut down for a test: `episodes` demonstration episodes
/// (the first 10 fit the statistics), `steps` steps of batch 8 at 2e-3 after 5 warm-up steps, a
/// curve point every 10 steps, no EMA.
pub fn quick<R: Recipe>(recipe: R, episodes: u64, steps: usize) -> R {
    let over = format!(
        r#"{{"episodes": {episodes}, "stats_episodes": 10, "steps": {steps}, "batch": 8, "lr": 2e-3,
            "warmup": 5, "log_every": 10, "ema_decay": 0.0}}"#
    );
    with_json_overrides(recipe, Some(&over), "quick").unwrap()
}

/// The folder `scratch(name)` of a model of `spec` trained on `task` (its weights `varmap`, its
/// run `report`), as its trainer binary writes it: the weights, `config.json` and the profile.
pub fn save_folder<S: TrainerSpec>(
    name: &str,
    task: &TaskConfig,
    spec: &S,
    varmap: &VarMap,
    report: &S::Report,
) -> PathBuf {
    let dir = scratch(name);
    varmap.save(S::File::weights(&dir)).unwrap();
    let file = spec.clone().file(task.clone(), S::run(report).stats.clone());
    std::fs::write(dir.join("config.json"), serde_json::to_string(&file).unwrap()).unwrap();
    std::fs::write(dir.join(format!("{}.toml", S::ID)), spec.profile_toml(task).unwrap()).unwrap();
    dir
}

/// Three replans of held-out episode 0 under `profile` in native and in stateful mode: every
/// replan hands the task the whole chunk of 16 finite actions, and the native mode runs no
/// anticipatory prefix. Returns the stateful run's replan paths.
pub fn stateful_paths(model: &dyn TrainedModel, profile: &Profile) -> Vec<ReplanPath> {
    let mut stateful = Vec::new();
    for mode in [Mode::Native, Mode::Stateful] {
        let mut policy = model.policy(profile.clone().with_mode(mode), 195).unwrap();
        let mut env = SimEnv::new(model.task().clone(), Split::Heldout, 0);
        let mut chunks = Vec::new();
        let report =
            run_episode(&mut *policy, &mut env, 0, 3, &mut |out| chunks.push(out.actions.values.clone())).unwrap();
        assert_eq!(report.records.len(), 3, "{mode:?}");
        // every replan hands the whole 16-action chunk to the task (which executes 8)
        assert_eq!(chunks.len(), 3);
        for chunk in &chunks {
            assert_eq!(chunk.len(), 16 * 2, "{mode:?}");
            assert!(chunk.iter().all(|v| v.is_finite()), "{mode:?}");
        }
        let paths: Vec<ReplanPath> = report.records.iter().map(|r| r.path).collect();
        match mode {
            Mode::Native => assert!(!paths.iter().any(prefixed), "{paths:?}"),
            _ => stateful = paths,
        }
    }
    stateful
}

/// Whether a replan ran an anticipatory prefix.
pub fn prefixed(path: &ReplanPath) -> bool {
    matches!(path, ReplanPath::AcceptedPrefix | ReplanPath::RejectedPrefix)
}

/// `load` refuses a folder without `config.json` and one with a malformed one, naming the file.
pub fn refuses_bad_folders<E: Display>(name: &str, load: impl Fn(&Path) -> Option<E>) {
    let dir = scratch(name);
    let err = load(&dir).expect("no config.json").to_string();
    assert!(err.contains("config.json"), "{err}");
    std::fs::write(dir.join("config.json"), r#"{"task": 1}"#).unwrap();
    let err = load(&dir).expect("a malformed config.json").to_string();
    assert!(err.contains("config.json"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The batched training pass's `losses` are the per-sample forward's `video` and `action`
/// (relative 1e-5, absolute below 1).
pub fn same_losses(losses: Losses, video: f64, action: f64) {
    let scalar = |x: Tensor| x.to_scalar::<f32>().unwrap() as f64;
    let (batched_video, batched_action) = (scalar(losses.video), scalar(losses.action));
    assert!((batched_video - video).abs() < 1e-5 * video.max(1.0), "video loss {batched_video} vs {video}");
    assert!((batched_action - action).abs() < 1e-5 * action.max(1.0), "action loss {batched_action} vs {action}");
}
