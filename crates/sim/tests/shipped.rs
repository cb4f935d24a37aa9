//! The shipped checkpoint (`models/tiny`) cannot silently rot: it is what the documented
//! recipe produces (config and recipe match the code's defaults), its sampled action chunks
//! still imitate the expert on held-out observations, and it still solves held-out episodes.

use candle_core::Device;
use wamachine_policy::{run_episode, Mode, Policy};
use wamachine_sim::tiny::{read_train_log, ModelFile, TinyModel, TinySpec, TrainConfig, SHIPPED_STAGES};
use wamachine_sim::{
    demonstrate, raw_observation, DemoConfig, EpisodeSpec, Expert, ModelFolder, SimEnv, Split, TaskConfig,
};
use wamachine_stateful::Profile;

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/tiny");

/// Held-out episodes of the closed-loop check (fixed seeds; goals cycle red, green, blue).
const EPISODES: u64 = 12;
/// Lowest native successes accepted on them (README "Tests": 12/12 measured at release, 5/12
/// after stage 3).
const MIN_SUCCESSES: usize = 10;
/// Held-out episodes whose expert chunks the imitation check compares with.
const IMITATION_EPISODES: u64 = 6;
/// Highest accepted mean squared error of the sampled chunk against the expert's (README
/// "Tests": 0.034 measured at release, 0.097 after stage 3, 0.194 after stage 1; always
/// predicting zero scores 0.326).
const MAX_ACTION_MSE: f64 = 0.06;

#[test]
fn shipped_checkpoint_is_the_documented_recipe() {
    let file = ModelFile::read(DIR.as_ref()).unwrap();
    assert_eq!(file.task, TaskConfig::reacher(), "config.json task = TaskConfig::reacher()");
    assert_eq!(file.tiny, TinySpec::shipped(), "config.json size = TinySpec::shipped()");
    assert_eq!(file.stats.mean.len(), file.tiny.latent_channels());
    let log = read_train_log(DIR.as_ref()).unwrap();
    assert_eq!(log.len(), SHIPPED_STAGES, "train.json has one report per stage");
    for (k, report) in log.iter().enumerate() {
        let stage = k + 1;
        // Each run carried a wall-clock safety stop (`max_seconds`) that did not trigger; the
        // `init` path is where the previous stage's weights lay on the training machine.
        assert_eq!(report.train.init.is_some(), stage > 1, "stage {stage} starts from the previous one");
        let recipe = TrainConfig { max_seconds: None, init: None, ..report.train.clone() };
        assert_eq!(
            Some(recipe),
            TrainConfig::shipped_stage(stage),
            "train.json stage {stage} = shipped_stage({stage})"
        );
        assert_eq!(report.steps_done, report.train.steps, "stage {stage} was not cut short");
        assert_eq!(report.stats, file.stats, "stage {stage} fitted the same latent statistics");
    }
    let (first, last) = (&log[0].curve[0], log.last().unwrap().curve.last().unwrap());
    assert!(last.loss < 0.5 * first.loss, "the loss fell: {} -> {}", first.loss, last.loss);
    let (a0, a1) = (log[0].curve.last().unwrap().action_mse, last.action_mse);
    assert!(a1 < a0, "the continued stages lowered the action error: {a0} -> {a1}");
}

/// The shipped model on the road, native (5 calls × 8 blocks per replan, noise seed 195).
fn native_policy() -> (impl Policy, ModelFile) {
    let model = TinyModel::load(DIR.as_ref(), &Device::Cpu).unwrap();
    let profile = Profile::from_file(format!("{DIR}/tiny.toml")).unwrap().with_mode(Mode::Native);
    (model.policy(profile, 195).unwrap(), model.file().clone())
}

#[test]
fn shipped_checkpoint_imitates_the_expert_on_held_out_observations() {
    let (mut policy, file) = native_policy();
    let (mut se, mut s0, mut n) = (0f64, 0f64, 0usize);
    for (k, spec) in EpisodeSpec::range(Split::Heldout, 500, IMITATION_EPISODES).into_iter().enumerate() {
        let (samples, _) = demonstrate(&file.task, &DemoConfig::default(), spec, &mut Expert::default()).unwrap();
        policy.begin(spec.goal.instruction(), k as u64).unwrap();
        for sample in &samples {
            let got = policy.act(&raw_observation(&sample.observation)).unwrap().actions.values;
            // the world executes the actions clipped to [−1, 1]
            for (a, b) in got.iter().zip(sample.actions.iter().flatten()) {
                se += (a.clamp(-1.0, 1.0) as f64 - *b as f64).powi(2);
                s0 += (*b as f64).powi(2);
                n += 1;
            }
        }
        assert!(n > 0, "episode {k} has samples");
    }
    let (mse, zero) = (se / n as f64, s0 / n as f64);
    println!("action MSE against the expert: {mse:.4} (zero prediction {zero:.4}, {n} values)");
    assert!(mse <= MAX_ACTION_MSE, "action MSE {mse} > {MAX_ACTION_MSE}");
    assert!(mse < 0.75 * zero, "the model beats predicting zero: {mse} vs {zero}");
}

#[test]
fn shipped_checkpoint_solves_held_out_episodes() {
    let (mut policy, file) = native_policy();
    let mut env = SimEnv::new(file.task.clone(), Split::Heldout, 0);
    for episode in 0..EPISODES {
        run_episode(&mut policy, &mut env, episode, usize::MAX, &mut |_| ()).unwrap();
    }
    let successes = env.outcomes().iter().filter(|o| o.success).count();
    println!("native {successes}/{EPISODES}");
    assert!(successes >= MIN_SUCCESSES, "native {successes}/{EPISODES} < {MIN_SUCCESSES}");
}
