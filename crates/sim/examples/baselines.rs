//! Success rates of the expert and the two baselines on held-out episodes:
//! `cargo run --release -p wamachine-sim --example baselines -- [EPISODES]`
//! (`SIM_CONFIG='{"hold_steps": 8}'` overrides fields of [`TaskConfig::reacher`]).

use wamachine_sim::{evaluate, EpisodeSpec, Expert, OpenLoop, RandomController, Split, TaskConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: u64 = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(1000);
    // Optional overrides as a JSON object, e.g. `SIM_CONFIG='{"hold_steps": 8}'`.
    let mut cfg = serde_json::to_value(TaskConfig::reacher())?;
    if let Ok(over) = std::env::var("SIM_CONFIG") {
        let over: serde_json::Value = serde_json::from_str(&over)?;
        for (k, v) in over.as_object().ok_or("SIM_CONFIG must be a JSON object")? {
            cfg[k] = v.clone();
        }
    }
    let cfg: TaskConfig = serde_json::from_value(cfg)?;
    cfg.validate()?;
    let specs = EpisodeSpec::range(Split::Heldout, 0, n);
    for eval in [
        evaluate(&cfg, &specs, &mut Expert::default())?,
        evaluate(&cfg, &specs, &mut OpenLoop::new(Expert::default()))?,
        evaluate(&cfg, &specs, &mut RandomController::default())?,
    ] {
        println!(
            "{:<20} success {:>6.1}% ({}/{}), mean steps to success {:.1}, mean replans {:.2}",
            eval.controller,
            100.0 * eval.success_rate,
            eval.successes,
            eval.episodes,
            eval.mean_success_steps,
            eval.mean_replans
        );
    }
    Ok(())
}
