//! Closed-loop evaluation of a trained tiny model.
//!
//! `eval-tiny --model DIR [--modes native,stateful,no_tr,no_or,no_rr] [--baselines]
//! [--episodes N] [--first K] [--split train|heldout] [--profile FILE] [--set KEY=VALUE]…
//! [--seed S] [--no-compare] [--device cpu|cuda] [--json FILE]`
//!
//! `--modes` runs the model through the stateful runtime (the Cosmos adapter in the engine,
//! the task as observation source), every mode on the same episodes and noise; `--baselines`
//! runs the model directly on the task with the native sampler, and its open-loop replay.

use std::path::PathBuf;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::Device;
use serde_json::json;
use wamachine_sim::tiny::eval::{evaluate_mode, EvalOptions, EvalReport};
use wamachine_sim::tiny::{TinyModel, TinyPolicy};
use wamachine_sim::{evaluate, EpisodeSpec, OpenLoop, Split};
use wamachine_stateful::{Mode, Profile};

const USAGE: &str = "eval-tiny [--model DIR] [--modes native,stateful,no_tr,no_or,no_rr] [--baselines]
          [--episodes N] [--first K] [--split train|heldout] [--profile FILE]
          [--set KEY=VALUE]... [--seed S] [--no-compare] [--device cpu|cuda] [--json FILE]";

fn mode(key: &str) -> Result<Mode> {
    Mode::ALL.into_iter().find(|m| m.key() == key).with_context(|| format!("unknown mode {key}"))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut dir = PathBuf::from("models/tiny");
    let mut opts = EvalOptions { modes: Vec::new(), ..EvalOptions::default() };
    let (mut baselines, mut device, mut json_out, mut profile_path, mut sets) =
        (false, Device::Cpu, None, None::<PathBuf>, Vec::<String>::new());
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--help" | "-h" => {
                println!("{USAGE}");
                return Ok(());
            }
            "--baselines" => baselines = true,
            "--no-compare" => opts.compare_native = false,
            _ => {
                let val = it.next().with_context(|| format!("{a} needs a value"))?;
                match a.as_str() {
                    "--model" => dir = PathBuf::from(val),
                    "--modes" => opts.modes = val.split(',').map(mode).collect::<Result<_>>()?,
                    "--episodes" => opts.episodes = val.parse()?,
                    "--first" => opts.first = val.parse()?,
                    "--seed" => opts.seed = val.parse()?,
                    "--split" => {
                        opts.split = match val.as_str() {
                            "train" => Split::Train,
                            "heldout" => Split::Heldout,
                            other => bail!("unknown split {other}"),
                        }
                    }
                    "--profile" => profile_path = Some(PathBuf::from(val)),
                    "--set" => sets.push(val.clone()),
                    "--device" => {
                        device = match val.as_str() {
                            "cpu" => Device::Cpu,
                            "cuda" => Device::new_cuda(0)?,
                            other => bail!("unknown device {other}"),
                        }
                    }
                    "--json" => json_out = Some(PathBuf::from(val)),
                    other => bail!("unknown argument {other}"),
                }
            }
        }
    }
    let mut out = json!({});
    if baselines {
        let (policy, file) = TinyPolicy::load(&dir, &device).map_err(|e| anyhow!("{e}"))?;
        let specs = EpisodeSpec::range(opts.split, opts.first, opts.episodes);
        let mut policy = policy;
        let direct = evaluate(&file.task, &specs, &mut policy)?;
        let open = evaluate(&file.task, &specs, &mut OpenLoop::new(policy))?;
        for e in [&direct, &open] {
            println!("{:<24} success {:>5.1}% ({}/{})", e.policy, 100.0 * e.success_rate, e.successes, e.episodes);
        }
        out["baselines"] = json!({
            "native_direct": { "success_rate": direct.success_rate, "episodes": direct.episodes },
            "open_loop": { "success_rate": open.success_rate, "episodes": open.episodes },
        });
    }
    if !opts.modes.is_empty() {
        let model = TinyModel::load(&dir, &device).map_err(|e| anyhow!("{e}"))?;
        let path = profile_path.unwrap_or_else(|| dir.join("tiny.toml"));
        let mut profile = Profile::from_file(&path)?;
        profile.apply_overrides(sets.iter().map(String::as_str))?;
        let mut modes = Vec::new();
        for &m in &opts.modes {
            let r = evaluate_mode(&model, &profile, m, &opts, &device, |_| ())?;
            let rep = &r.report;
            println!(
                "{:<9} success {:>5.1}%  replans {:>5}  DiT ms/replan {:>7.2}  layer evals/replan {:>6.2}  r_rr {}  skip {}  r_or {}  coverage {}  rmse {}  ({:.0} s)",
                r.mode,
                100.0 * rep.success_rate.unwrap_or(f64::NAN),
                rep.replans,
                rep.gpu_ms_per_replan,
                rep.layer_evals_per_replan,
                fmt(rep.r_rr),
                fmt(rep.skip_fraction),
                fmt(rep.r_or),
                fmt(rep.coverage),
                fmt(rep.action_rmse_vs_native),
                r.seconds
            );
            modes.push(r);
        }
        let report = EvalReport { split: opts.split, first: opts.first, episodes: opts.episodes, modes };
        let card = match &device {
            Device::Cpu => "cpu".to_string(),
            _ => "cuda:0".to_string(),
        };
        let mut j =
            report.to_json(&model.file().tiny.size_label(), if device.is_cpu() { "cpu" } else { "cuda" }, &card);
        j["profile_overrides"] = json!(sets);
        j["details"] =
            json!(report.modes.iter().map(|m| (m.mode.clone(), json!(m.details))).collect::<serde_json::Map<_, _>>());
        j["gates"] =
            json!(report.modes.iter().map(|m| (m.mode.clone(), m.gates.summary())).collect::<serde_json::Map<_, _>>());
        out["eval"] = j;
    }
    if let Some(path) = json_out {
        std::fs::write(&path, serde_json::to_string_pretty(&out)?)?;
    }
    Ok(())
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.3}"))
}
