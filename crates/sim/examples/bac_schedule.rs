//! BAC's per-layer update schedule of a trained reacher model, calibrated on train-split
//! episodes (never the held-out ones): native replans with every layer's residual recorded,
//! then the Adaptive Caching Scheduler and the Bubbling Union with the profile's `updates` and
//! `bubbling`. Prints the `branch` entries of `[profile.baselines.bac]`:
//! `cargo run --release -p wamachine-sim --example bac_schedule -- cosmos|fastwam DIR [EPISODES] [FIRST]`
//! (defaults 20 episodes from train episode 20000, past every demonstration).

use std::path::Path;

use candle_core::Device;
use wamachine_policy::calibrate::bac_calibration;
use wamachine_policy::{Adapter, WamPolicy};
use wamachine_sim::fastwam::FastWamModel;
use wamachine_sim::tiny::TinyModel;
use wamachine_sim::{SimEnv, Split, TaskConfig};
use wamachine_stateful::Profile;

fn schedules<A: Adapter>(
    mut policy: WamPolicy<A>,
    task: &TaskConfig,
    profile: &Profile,
    episodes: u64,
    first: u64,
) -> Result<(), Box<dyn std::error::Error>> {
    let bac = profile.baselines.bac.as_ref().ok_or("the profile has no [profile.baselines.bac]")?;
    let mut env = SimEnv::new(task.clone(), Split::Train, first);
    let calibration = bac_calibration(&mut policy, &mut env, 0..episodes, usize::MAX)?;
    println!("# {episodes} train-split episodes from {first}: updates = {}, bubbling = {}", bac.updates, bac.bubbling);
    for (branch, c) in bac.branch.iter().zip(&calibration) {
        let schedule = if branch.cached { c.schedule(bac.updates, bac.bubbling) } else { Vec::new() };
        let computed: usize = schedule.iter().map(Vec::len).sum();
        println!("# {}: {} replans, {computed} layer updates per replan", branch.name, c.replans);
        println!("{{ name = \"{}\", cached = {}, schedule = {:?} }},", branch.name, branch.cached, schedule);
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (arch, dir) = match args.as_slice() {
        [a, d, ..] => (a.as_str(), Path::new(d)),
        _ => return Err("usage: bac_schedule cosmos|fastwam DIR [EPISODES] [FIRST]".into()),
    };
    let episodes: u64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let first: u64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(20_000);
    let device = Device::Cpu;
    match arch {
        "cosmos" => {
            let model = TinyModel::load(dir, &device)?;
            let profile = Profile::from_file(dir.join("tiny.toml"))?;
            schedules(model.policy(profile.clone(), 195)?, &model.file().task, &profile, episodes, first)
        }
        "fastwam" => {
            let model = FastWamModel::load(dir, &device)?;
            let architecture = Profile::from_model_toml(include_str!("../../../models/fastwam.toml"))?;
            let profile = Profile::from_file(dir.join("fastwam.toml"))?.with_missing_baselines(&architecture.baselines);
            let task = wamachine_sim::tiny::eval::TrainedModel::task(&model).clone();
            schedules(model.policy(profile.clone(), 195)?, &task, &profile, episodes, first)
        }
        other => Err(format!("unknown architecture `{other}`, expected cosmos or fastwam").into()),
    }
}
