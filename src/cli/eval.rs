//! `wamachine eval`: closed-loop episodes of a *trained* reacher model — the Cosmos-architecture
//! `models/tiny/` (default), a Fast-WAM-IDM folder (`--model fastwam`) or a Motus folder
//! (`--model motus`; crates/sim) — on the
//! moving-target reacher, on the road (the task's rendered
//! frames and proprio → the policy → actions), per mode (native, stateful, ablations) on the
//! same episode seeds and noise: success rate, the profile §6 metrics and the
//! stateful-vs-native action RMSE.
//!
//! The JSON is the bench report shape (CONVENTIONS "Names") with `success_rate` in every mode,
//! plus `split`, `first_episode`, `episodes` and `seed` beside it; `--baselines` adds the
//! model's open-loop replay (native, fed the frozen-world belief after the first observation)
//! and the random controller on the same seeds under `baselines`. Beside `modes`: `gates`, the RR
//! and OR gate evidence per mode (deciles; RR per path and stage), and `paired_vs_native`, each
//! non-native mode's 2 × 2 success table against native on the same episodes (won, lost,
//! McNemar's exact p, the success ratio with its 95 % interval), and `costs`: what each mode
//! spends beside the DiT clock (RTC's VJP time, VLA-Cache's reused token-layers, actions per
//! replan). `--mode compare` runs the paper's comparison (native, stateful and the four baseline
//! accelerators); `--plot` draws its speedup-vs-success trade-off.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::str::FromStr;

use anyhow::{anyhow, Context, Result};
use clap::ValueEnum;
use serde_json::{json, Map, Value};
use wamachine_policy::build::ModelId;
use wamachine_sim::fastwam::FastWamModel;
use wamachine_sim::motus::MotusModel;
use wamachine_sim::paired::{wilson, Paired};
use wamachine_sim::tiny::eval::{evaluate_mode, EvalOptions, ModeResult, TrainedModel};
use wamachine_sim::tiny::TinyModel;
use wamachine_sim::{EpisodeSpec, OpenLoop, PolicyController, RandomController, Split};
use wamachine_stateful::{Mode, Profile};

use super::bench::{progress_bar, ModeArg};
use super::run::ModeRun;
use super::{compare, report};

/// Episode split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SplitArg {
    /// The training seeds (the demonstrations are episodes `0..3000` of it): for tuning.
    Train,
    /// Seeds never seen in training: for reporting.
    Heldout,
}

impl SplitArg {
    fn split(&self) -> Split {
        match self {
            SplitArg::Train => Split::Train,
            SplitArg::Heldout => Split::Heldout,
        }
    }

    fn as_str(&self) -> &'static str {
        match self {
            SplitArg::Train => "train",
            SplitArg::Heldout => "heldout",
        }
    }
}

/// The trained model's architecture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ModelArg {
    /// The tiny Cosmos-architecture model (`models/tiny`, profile `tiny.toml`).
    Cosmos,
    /// The reacher Fast-WAM-IDM (a `train-fastwam` folder, profile `fastwam.toml`).
    Fastwam,
    /// The reacher Motus (a `train-motus` folder, profile `motus.toml`).
    Motus,
}

impl ModelArg {
    /// Loads the folder, with the name of its profile file and its report id / size.
    fn load(
        &self,
        dir: &Path,
        device: &candle_core::Device,
    ) -> Result<(Box<dyn TrainedModel>, &'static str, &'static str)> {
        let err = |e: wamachine_policy::PolicyError| anyhow!("{e}");
        Ok(match self {
            ModelArg::Cosmos => (Box::new(TinyModel::load(dir, device).map_err(err)?), "tiny.toml", "cosmos"),
            ModelArg::Fastwam => (Box::new(FastWamModel::load(dir, device).map_err(err)?), "fastwam.toml", "fastwam"),
            ModelArg::Motus => (Box::new(MotusModel::load(dir, device).map_err(err)?), "motus.toml", "motus"),
        })
    }
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The model's architecture (`fastwam` and `motus` need `--model-dir`).
    #[arg(long, value_enum, default_value = "cosmos")]
    pub model: ModelArg,
    /// Closed-loop episodes per mode (the same seeds in every mode).
    #[arg(long, default_value_t = 200)]
    pub episodes: u64,
    /// Modes to run (native is the baseline of every comparison and always runs first).
    #[arg(long, value_enum, default_value = "stateful")]
    pub mode: ModeArg,
    /// Episode seeds: `heldout` (reporting) or `train` (profile tuning).
    #[arg(long, value_enum, default_value = "heldout")]
    pub split: SplitArg,
    /// First episode index of the split.
    #[arg(long, default_value_t = 0)]
    pub first: u64,
    /// The model folder (`config.json`, `weights.safetensors` and the profile: `tiny.toml`,
    /// `fastwam.toml` or `motus.toml`); default: the shipped `models/tiny`.
    #[arg(long, value_name = "DIR")]
    pub model_dir: Option<PathBuf>,
    /// Profile file instead of the folder's (`<model-dir>/tiny.toml`, `fastwam.toml`, `motus.toml`).
    #[arg(long, value_name = "FILE")]
    pub profile: Option<PathBuf>,
    /// Profile override `key=value` (repeatable), e.g. `--set rr.gamma_cos=0.99`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Also run the model's open-loop replay (native; after the first observation it sees only
    /// its frozen-world belief) and the random controller on the same episodes.
    #[arg(long)]
    pub baselines: bool,
    /// `cpu`, `cuda` or `cuda:N` (CUDA needs a `--features cuda` build).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Base seed of the per-(episode, replan) noise.
    #[arg(long, default_value_t = 195)]
    pub seed: u64,
    /// Skip the untimed native reference replans (then action_rmse_vs_native is null).
    #[arg(long)]
    pub no_compare: bool,
    /// Write the JSON report here (`-`: stdout).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Write the trade-off plot here (SVG): DiT speedup over native against success, one point
    /// per mode.
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

/// The shipped model folder: `models/tiny` under the working directory, else the one of
/// this source tree.
pub fn default_model_dir() -> PathBuf {
    let local = PathBuf::from("models/tiny");
    if local.join("weights.safetensors").is_file() {
        return local;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/tiny")
}

/// The eval of one mode as the CLI's [`ModeRun`] (for the shared tables).
pub fn mode_run(r: &ModeResult) -> ModeRun {
    let mode = Mode::ALL.into_iter().find(|m| m.key() == r.mode).expect("a runtime mode key");
    ModeRun { mode, episodes: r.episodes.clone(), seconds: r.seconds }
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{:.1}%", 100.0 * x))
}

/// The 2 × 2 success table of `native` against `other` over their common episodes.
fn paired(native: &ModeResult, other: &ModeResult) -> Option<Paired> {
    let wins = |r: &ModeResult| r.outcomes.iter().map(|o| o.success).collect::<Vec<_>>();
    Paired::new(&wins(native), &wins(other))
}

fn paired_json(t: &Paired) -> Value {
    json!({
        "both": t.both,
        "won": t.won,
        "lost": t.lost,
        "neither": t.neither,
        "mcnemar_p": t.mcnemar_p(),
        "success_ratio": t.ratio(),
        "success_ratio_95": t.ratio_interval().map(|ci| [ci.lo, ci.hi]),
    })
}

pub fn run(args: EvalArgs) -> Result<ExitCode> {
    let device = wamachine_core::device::parse(&args.device).context("--device")?;
    if args.episodes == 0 {
        anyhow::bail!("--episodes must be at least 1");
    }
    let dir = match (&args.model_dir, args.model) {
        (Some(dir), _) => dir.clone(),
        (None, ModelArg::Cosmos) => default_model_dir(),
        (None, ModelArg::Fastwam) => anyhow::bail!("--model fastwam needs --model-dir (a train-fastwam folder)"),
        (None, ModelArg::Motus) => anyhow::bail!("--model motus needs --model-dir (a train-motus folder)"),
    };
    let (model, profile_file, model_id) = args
        .model
        .load(&dir, &device)
        .with_context(|| format!("loading the {:?} model from {}", args.model, dir.display()))?;
    let profile_path = args.profile.clone().unwrap_or_else(|| dir.join(profile_file));
    // the baseline accelerators' tables the folder's profile lacks: its architecture's
    let architecture = ModelId::from_str(model_id).map_err(|e| anyhow!("{e}"))?.profile();
    let mut profile = Profile::from_file(&profile_path)
        .with_context(|| format!("profile {}", profile_path.display()))?
        .with_missing_baselines(&architecture.baselines);
    profile
        .apply_overrides(args.sets.iter().map(String::as_str))
        .with_context(|| format!("profile overrides `{}`", args.sets.join("` `")))?;
    let task = model.task().clone();
    let label = model.size_label();
    println!(
        "wamachine eval: the trained {model_id} reacher model ({label}, {}) on the moving-target reacher",
        dir.display()
    );
    println!(
        "  {} {} episodes ({}..{}), noise seed {}; device {} ({}); DiT time = {}",
        args.episodes,
        args.split.as_str(),
        args.first,
        args.first + args.episodes,
        args.seed,
        wamachine_core::device::name(&device),
        report::card(&device),
        super::clock::describe(&device)
    );
    if !args.sets.is_empty() {
        println!("  overrides: {}", args.sets.join(", "));
    }
    let modes = args.mode.modes();
    let opts = EvalOptions {
        split: args.split.split(),
        first: args.first,
        episodes: args.episodes,
        seed: args.seed,
        modes: modes.clone(),
        compare_native: !args.no_compare,
        ..EvalOptions::default()
    };
    let bar = progress_bar(args.episodes * modes.len() as u64);
    let mut results = Vec::new();
    for (k, &mode) in modes.iter().enumerate() {
        let mut done = 0u64;
        bar.set_message(mode.key().to_string());
        let r = evaluate_mode(model.as_ref(), &profile, mode, &opts, |_| {
            done += 1;
            bar.set_position(k as u64 * args.episodes + done);
        })
        .with_context(|| format!("mode {}", mode.key()))?;
        results.push(r);
    }
    bar.finish_and_clear();

    let runs: Vec<ModeRun> = results.iter().map(mode_run).collect();
    println!();
    print!("{}", report::bench_table(&runs));
    println!();
    let native = results.iter().find(|r| r.mode == "native");
    for (r, run) in results.iter().zip(&runs) {
        let m = &r.report;
        let (wins, n) = (r.outcomes.iter().filter(|o| o.success).count(), r.outcomes.len());
        let interval = wilson(wins, n).map_or("-".into(), |w| format!("[{:.1}, {:.1}]", 100.0 * w.lo, 100.0 * w.hi));
        let layer_x = native
            .filter(|_| m.layer_evals_per_replan > 0.0)
            .map_or("-".into(), |n| format!("{:.2}x", n.report.layer_evals_per_replan / m.layer_evals_per_replan));
        println!(
            "  {:<8} success {:>6} {interval} ({wins}/{n}); DiT layer evals/replan {:.1} ({layer_x}); paths: {} ({:.1} s)",
            r.mode,
            pct(m.success_rate),
            m.layer_evals_per_replan,
            report::paths_line(run),
            r.seconds
        );
        println!("           {}", compare::costs_line(r));
        if let Some(t) = native.filter(|_| r.mode != "native").and_then(|n| paired(n, r)) {
            let ratio = match (t.ratio(), t.ratio_interval()) {
                (Some(x), Some(ci)) => {
                    format!("{:.1}% of native [{:.1}, {:.1}]", 100.0 * x, 100.0 * ci.lo, 100.0 * ci.hi)
                }
                (Some(x), None) => format!("{:.1}% of native", 100.0 * x),
                _ => "-".into(),
            };
            println!(
                "           vs native on the same episodes: {ratio}; won {}, lost {} (McNemar p = {:.3})",
                t.won,
                t.lost,
                t.mcnemar_p()
            );
        }
    }

    let mut baselines = Map::new();
    if args.baselines {
        let specs = EpisodeSpec::range(opts.split, opts.first, opts.episodes);
        let mut native = model.policy(profile.clone().with_mode(Mode::Native), args.seed)?;
        let open = wamachine_sim::evaluate(&task, &specs, &mut OpenLoop::new(PolicyController::new(native.as_mut())))?;
        let random = wamachine_sim::evaluate(&task, &specs, &mut RandomController::default())?;
        for e in [&open, &random] {
            println!(
                "  baseline {:<26} success {:>6} ({}/{})",
                e.controller,
                pct(Some(e.success_rate)),
                e.successes,
                e.episodes
            );
            baselines.insert(
                if e.controller.starts_with("open") { "open_loop" } else { "random" }.into(),
                json!({ "policy": e.controller, "success_rate": e.success_rate, "episodes": e.episodes }),
            );
        }
    }

    let mut out = report::bench_json(model_id, "tiny-trained", &device, "f32", &runs);
    let obj = out.as_object_mut().expect("an object");
    obj.insert("split".into(), json!(args.split.as_str()));
    obj.insert("first_episode".into(), json!(args.first));
    obj.insert("episodes".into(), json!(args.episodes));
    obj.insert("seed".into(), json!(args.seed));
    obj.insert("weights".into(), json!(dir.display().to_string()));
    // beside `modes` (whose entries keep exactly the bench fields): the gate evidence per mode
    // and each mode's paired comparison with native
    let gates: Map<String, Value> = results.iter().map(|r| (r.mode.clone(), r.gates.summary())).collect();
    let paired_vs_native: Map<String, Value> = results
        .iter()
        .filter(|r| r.mode != "native")
        .filter_map(|r| Some((r.mode.clone(), paired_json(&paired(native?, r)?))))
        .collect();
    obj.insert("gates".into(), Value::Object(gates));
    obj.insert("costs".into(), compare::costs_json(&results));
    obj.insert("paired_vs_native".into(), Value::Object(paired_vs_native));
    if !baselines.is_empty() {
        obj.insert("baselines".into(), Value::Object(baselines));
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&out).expect("plain JSON");
        if path.as_os_str() == "-" {
            println!("{text}");
        } else {
            std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
            println!("  JSON: {}", path.display());
        }
    }
    if let Some(path) = &args.plot {
        let title = format!("{model_id} reacher ({label}): {} {} episodes", args.episodes, args.split.as_str());
        compare::tradeoff_svg(path, &title, &results, &runs)?;
        println!("  plot: {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}
