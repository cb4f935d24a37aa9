//! `wamachine bench`: N replans of one model per mode on synthetic camera frames through the
//! road (preprocess, encoders, DiT, readout); the profile §6 metrics (mean headline, p50, p95),
//! the CONVENTIONS JSON and the SVG plot.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::ValueEnum;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use wamachine_core::nn::fused;
use wamachine_policy::build::{self, BuildOptions, Size, Weights};
use wamachine_stateful::Mode;

use super::report;
use super::run::{run_modes, ExecutionArg, RunOptions};
use super::{DtypeArg, ModelArg, SizeArg};

/// Which modes to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ModeArg {
    /// Native inference only.
    Native,
    /// Native (the baseline) and stateful.
    Stateful,
    /// native, stateful, no_tr, no_or and no_rr side by side.
    Ablation,
    /// Native and stateful without Trajectory Remapping.
    #[value(name = "no_tr")]
    NoTr,
    /// Native and stateful without Observation Rebinding.
    #[value(name = "no_or")]
    NoOr,
    /// Native and stateful without Residual Rescaling.
    #[value(name = "no_rr")]
    NoRr,
    /// Native and RTI-DP (warm-started few-step replans, one action executed per replan).
    #[value(name = "rti_dp")]
    RtiDp,
    /// Native and RTC (real-time chunking: the executing prefix frozen, VJP guidance).
    Rtc,
    /// Native and VLA-Cache (static, task-irrelevant observation tokens reused).
    #[value(name = "vla_cache")]
    VlaCache,
    /// Native and BAC (per-layer update schedules).
    Bac,
    /// The paper's comparison: native, stateful, rti_dp, rtc, vla_cache and bac side by side.
    Compare,
}

impl ModeArg {
    pub fn modes(&self) -> Vec<Mode> {
        match self {
            ModeArg::Native => vec![Mode::Native],
            ModeArg::Stateful => vec![Mode::Native, Mode::Stateful],
            ModeArg::Ablation => Mode::ABLATION.to_vec(),
            ModeArg::Compare => Mode::COMPARE.to_vec(),
            ModeArg::NoTr => vec![Mode::Native, Mode::NoTr],
            ModeArg::NoOr => vec![Mode::Native, Mode::NoOr],
            ModeArg::NoRr => vec![Mode::Native, Mode::NoRr],
            ModeArg::RtiDp => vec![Mode::Native, Mode::RtiDp],
            ModeArg::Rtc => vec![Mode::Native, Mode::Rtc],
            ModeArg::VlaCache => vec![Mode::Native, Mode::VlaCache],
            ModeArg::Bac => vec![Mode::Native, Mode::Bac],
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Architecture.
    #[arg(long, value_enum)]
    pub model: ModelArg,
    /// `small` / `tiny`: embedded configs of the golden widths (4 / 8 layers); `full`: the
    /// released architecture (without --checkpoint: seeded random weights, for timing only).
    /// The encoders (VAE, text, VLM) are built at the same size.
    #[arg(long, value_enum, default_value = "tiny")]
    pub size: SizeArg,
    /// Modes to run (native is the baseline of every comparison and always runs first).
    #[arg(long, value_enum, default_value = "stateful")]
    pub mode: ModeArg,
    /// Replans per episode.
    #[arg(long, default_value_t = 20)]
    pub replans: usize,
    /// Episodes per mode (the same seeds in every mode).
    #[arg(long, default_value_t = 1)]
    pub episodes: u64,
    /// `cpu`, `cuda` or `cuda:N` (CUDA needs a `--features cuda` build).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Weight and compute dtype.
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: DtypeArg,
    /// Real weights: a checkpoint file or `owner/name[:file]` in the local Hugging Face cache
    /// (loaded strictly, official key names).
    #[arg(long, value_name = "PATH|HF-ID")]
    pub checkpoint: Option<String>,
    /// DiT config instead of the size's: a golden-style `config.json` or a model file with a
    /// `[model]` table (the profile is fitted to its depth; the encoders follow --size).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Profile override `key=value` (repeatable), e.g. `--set or.force=rate:0.838
    /// --set rr.force=rate:0.816 --set rr.gamma_cos=0.9`; keys are the dotted paths of the
    /// `[profile]` table of models/<id>.toml.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Write the JSON report here (`-`: stdout).
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// On a GPU: write each mode's peak GPU memory and CUDA driver-call counts per replan
    /// (inside the DiT spans and in all; counted when `benches/gpu/copycount.c` is preloaded)
    /// here, as `{"model","device","card","modes":{key: {...}}}`.
    #[arg(long, value_name = "FILE")]
    pub gpu_json: Option<PathBuf>,
    /// Write the SVG plot (per-replan latency, acceptance timeline) here.
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    /// Seed of the weights, the episode inputs and the per-(episode, replan) noise.
    #[arg(long, default_value_t = 195)]
    pub seed: u64,
    /// Where the anticipatory prefix runs.
    #[arg(long, value_enum, default_value = "sync")]
    pub execution: ExecutionArg,
    /// Simulated action execution time per chunk in milliseconds (the window a concurrent
    /// prefix runs in).
    #[arg(long, default_value_t = 0.0, value_name = "MS")]
    pub exec_ms: f64,
    /// Skip the untimed native reference replans (then action_rmse_vs_native is null).
    #[arg(long)]
    pub no_compare: bool,
    /// On a GPU, run the block segments eagerly instead of replaying them as CUDA graphs.
    #[arg(long)]
    pub no_cuda_graphs: bool,
    /// Untimed native replans before measuring (warm-up).
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
}

pub fn run(args: BenchArgs) -> Result<ExitCode> {
    let device = wamachine_core::device::parse(&args.device).context("--device")?;
    if args.replans == 0 {
        anyhow::bail!("--replans must be at least 1");
    }
    if args.episodes == 0 {
        anyhow::bail!("--episodes must be at least 1");
    }
    let id = args.model.id();
    let opts = BuildOptions {
        size: args.size.size(),
        device: device.clone(),
        dtype: args.dtype.dtype(),
        checkpoint: args.checkpoint.clone(),
        config: args.config.clone(),
        seed: args.seed,
        cuda_graphs: !args.no_cuda_graphs,
    };
    let mut built = build::any(id, &opts).with_context(|| format!("building {id}"))?;
    let mut profile = built.policy.profile().clone();
    profile
        .apply_overrides(args.sets.iter().map(String::as_str))
        .with_context(|| format!("profile overrides `{}`", args.sets.join("` `")))?;
    built.policy.set_profile(profile)?;
    let size_label = if args.config.is_some() { "custom" } else { opts.size.as_str() };
    println!("wamachine bench: {} ({id}), size {size_label}: {}, {}", id.title(), built.label, built.weights);
    if matches!(built.weights, Weights::Random { .. }) && opts.size == Size::Full {
        println!("  full-size architecture with seeded random weights: for timing only, the actions mean nothing");
    }
    println!(
        "  device {} ({}), dtype {}; DiT time = {}",
        wamachine_core::device::name(&device),
        report::card(&device),
        args.dtype.as_str(),
        super::clock::describe(&device)
    );
    if device.is_cuda() && fused::enabled().len() < fused::Kernel::ALL.len() {
        let on: Vec<&str> = fused::enabled().iter().map(|k| k.name()).collect();
        println!("  fused kernels on (WAMACHINE_FUSED): [{}]", on.join(", "));
    }
    println!(
        "  observations: synthetic camera frames and states ({}), through the whole road",
        cameras_line(&*built.policy)
    );
    for note in &built.notes {
        println!("  {note}");
    }
    if !args.sets.is_empty() {
        println!("  overrides: {}", args.sets.join(", "));
    }
    let modes = args.mode.modes();
    let keys: Vec<&str> = modes.iter().map(Mode::key).collect();
    println!(
        "  modes {}; {} replan(s) x {} episode(s), warm-up {}, prefix {:?}{}",
        keys.join(", "),
        args.replans,
        args.episodes,
        args.warmup,
        args.execution,
        if args.exec_ms > 0.0 { format!(", {} ms per chunk executed", args.exec_ms) } else { String::new() }
    );

    let run_opts = RunOptions {
        replans: args.replans,
        episodes: args.episodes,
        seed: args.seed,
        execution: args.execution,
        exec_ms: args.exec_ms,
        compare_native: !args.no_compare,
        warmup: args.warmup,
    };
    let total = (modes.len() * args.replans) as u64 * args.episodes;
    let bar = progress_bar(total);
    let per_mode = args.replans as u64 * args.episodes;
    let mut done_modes = 0u64;
    let mut last = None;
    let (runs, gpu): (Vec<_>, Vec<_>) = run_modes(&mut *built.policy, &modes, &run_opts, &mut |mode, r| {
        if last != Some(mode) {
            if last.is_some() {
                done_modes += 1;
            }
            last = Some(mode);
        }
        bar.set_position(done_modes * per_mode + (r as u64).min(per_mode));
        bar.set_message(format!("{} replan {r}", mode.key()));
    })?
    .into_iter()
    .unzip();
    bar.finish_and_clear();

    println!();
    print!("{}", report::bench_table(&runs));
    println!();
    let native = report::native_details(&runs);
    for run in &runs {
        println!(
            "  {:<8} paths: {} ({:.1} s); layer evals/replan by branch: {}; DiT ms/replan by branch: {}",
            run.mode.key(),
            report::paths_line(run),
            run.seconds,
            report::branch_layers_line(run),
            report::branch_ms_line(run)
        );
        println!("  {:<8} road per replan: {}", run.mode.key(), report::road_line(run));
        if let Some(line) = report::cost_weighted_line(run, native.as_ref()) {
            println!("  {:<8} {line}", run.mode.key());
        }
    }
    print!("{}", report::gpu_lines(&runs, &gpu));
    if let Some(path) = &args.gpu_json {
        let json = report::gpu_json(id.as_str(), &device, &runs, &gpu);
        let text = serde_json::to_string_pretty(&json).expect("plain JSON");
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        println!("  GPU JSON: {}", path.display());
    }
    let json = report::bench_json(id.as_str(), size_label, &device, args.dtype.as_str(), &runs);
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&json).expect("plain JSON");
        if path.as_os_str() == "-" {
            println!("{text}");
        } else {
            std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
            println!("  JSON: {}", path.display());
        }
    }
    if let Some(path) = &args.plot {
        let title = format!(
            "{} ({size_label}, {}, {}) — per-replan DiT time and O2A latency",
            id,
            wamachine_core::device::name(&device),
            args.dtype.as_str()
        );
        super::plot::draw(path, &title, &runs)?;
        println!("  plot: {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// The cameras (H×W) and state length a policy reads.
pub fn cameras_line(policy: &dyn wamachine_policy::Policy) -> String {
    let inputs = policy.inputs();
    let cams: Vec<String> = inputs.cameras.iter().map(|c| format!("{} {}×{}", c.name, c.size.0, c.size.1)).collect();
    format!("{}; state {}", cams.join(", "), inputs.state_dim)
}

/// A progress bar on stderr when it is a terminal (hidden otherwise).
pub fn progress_bar(total: u64) -> ProgressBar {
    let bar = ProgressBar::new(total);
    if std::io::stderr().is_terminal() {
        bar.set_draw_target(ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40.cyan/blue} {pos}/{len} replans  {msg}")
                .expect("valid template")
                .progress_chars("=> "),
        );
    } else {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar
}
