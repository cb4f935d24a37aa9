//! The `wamachine` command line: `demo`, `bench`, `eval`, `serve`, `act`, `inspect`, `verify`.
//! Every command that runs a model in a loop drives it through the road of `wamachine-policy`
//! (raw observation → policy → engine → split DiT → solver → readout → actions).

pub mod act;
pub mod bench;
pub mod clock;
pub mod compare;
pub mod demo;
pub mod eval;
pub mod inspect;
pub mod plot;
pub mod report;
pub mod run;
pub mod serve;
mod verify;

use candle_core::DType;
use clap::{Parser, Subcommand, ValueEnum};
use std::process::ExitCode;
use wamachine_policy::build::{ModelId, Size};

/// wamachine — training-free stateful inference runtime for World Action Models
/// (Cosmos Policy, Fast-WAM-IDM, Motus): Trajectory Remapping, Observation Rebinding and
/// Residual Rescaling over native DiT inference.
#[derive(Debug, Parser)]
#[command(
    name = "wamachine",
    version,
    about,
    long_about = None,
    after_help = "Start with `wamachine demo` (embedded tiny models, no download, under a minute on 2 cores).\n\
                  Model ids: cosmos, fastwam, motus. Errors are one line on stderr; the exit status is non-zero."
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run a short closed-loop episode native and stateful on embedded models and print
    /// replans, DiT time per replan, O2A latency, speedups, r_RR, layer-skip, r_OR, coverage
    /// and the action RMSE against native. Cosmos: the tiny trained model on the reacher's
    /// rendered frames; Fast-WAM and Motus: tiny models with seeded random weights on synthetic
    /// camera frames.
    #[command(after_help = "Example: wamachine demo --model cosmos --replans 24")]
    Demo(demo::DemoArgs),
    /// Time N replans of one model per mode (native, stateful, ablations) on synthetic camera
    /// frames through the whole road (preprocess, encoders, DiT, readout) and report the
    /// profile §6 metrics (mean, p50, p95) as a table, the CONVENTIONS JSON and an SVG plot.
    #[command(after_help = "Examples:\n  \
        wamachine bench --model cosmos --size tiny --mode ablation --replans 30 --json out.json --plot out.svg\n  \
        wamachine bench --model fastwam --size full --device cuda --dtype bf16 --set or.force=rate:0.835 --set rr.force=rate:0.792\n  \
        wamachine bench --model cosmos --config tests/golden/cosmos/config.json --checkpoint tests/golden/cosmos/checkpoint.pt\n\
        JSON: {\"model\",\"size\",\"device\",\"dtype\",\"card\",\"modes\":{native|stateful|no_tr|no_or|no_rr|rti_dp|rtc|vla_cache|bac: {replans, gpu_ms_per_replan, gpu_ms_p50, \
        gpu_ms_p95, o2a_ms, o2a_ms_p50, o2a_ms_p95, r_rr, skip_fraction, r_or, coverage, layer_evals_per_replan, action_rmse_vs_native, \
        success_rate}}} (undefined ratios are null; success_rate is null: the synthetic loop has no task).")]
    Bench(bench::BenchArgs),
    /// Closed-loop episodes of the tiny trained Cosmos-architecture model (models/tiny) on the
    /// moving-target reacher's rendered frames through the road, per mode: success rate, the
    /// profile §6 metrics and the action RMSE against native.
    #[command(after_help = "Examples:\n  \
        wamachine eval --episodes 200 --mode stateful --json eval.json\n  \
        wamachine eval --episodes 50 --mode ablation --split train --set rr.gamma_cos=0.99 --baselines\n  \
        wamachine eval --episodes 200 --mode compare --json compare.json --plot compare.svg\n\
        JSON: the bench shape {\"model\",\"size\",\"device\",\"dtype\",\"card\",\"modes\":{...}} with success_rate in \
        every mode, plus split, first_episode, episodes, seed (and baselines with --baselines).")]
    Eval(eval::EvalArgs),
    /// Serve one model behind openpi's websocket protocol (what LIBERO, ALOHA and DROID
    /// clients and `openpi-client` speak): metadata first, lock-step msgpack requests and
    /// replies, state per connection, the anticipatory prefix while the client executes.
    #[command(after_help = "Examples:\n  \
        wamachine serve --model cosmos --size tiny --port 8000\n  \
        wamachine serve --model fastwam --size full --device cuda --dtype bf16 --mode stateful\n  \
        wamachine serve --model-dir models/tiny\n\
        GET /healthz answers OK, GET /metrics Prometheus text; docs/protocol.md describes the protocol.")]
    Serve(serve::ServeArgs),
    /// A client of `serve`: synthetic observations from the server's metadata, one or many
    /// connections, optional malformed traffic and simulated chunk execution; latency,
    /// throughput, replan paths and prefix readiness.
    #[command(after_help = "Examples:\n  \
        wamachine act --connect ws://127.0.0.1:8000 --requests 20\n  \
        wamachine act --connect ws://127.0.0.1:8000 --clients 8 --requests 50 --malformed 0.02 --json load.json\n  \
        wamachine act --connect ws://127.0.0.1:8000 --requests 50 --exec-ms 800 --prompt \"pick up the bowl\"")]
    Act(act::ActArgs),
    /// List a checkpoint's keys, shapes, dtypes and parameter count, and tell which model it
    /// is (closest architecture by key set, with its missing and unexpected keys).
    #[command(after_help = "Exit status 0 iff the file holds exactly one architecture's key set.\n\
        Example: wamachine inspect --checkpoint tests/golden/motus/mp_rank_00_model_states.pt --no-keys")]
    Inspect(inspect::InspectArgs),
    /// Check a model against golden vectors of the official code (one row per golden tensor).
    Verify(verify::VerifyArgs),
}

/// `--model`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ModelArg {
    /// Cosmos Policy (Cosmos-Predict2-2B fine-tuned for LIBERO).
    Cosmos,
    /// Fast-WAM-IDM (Wan2.2-TI2V-5B video DiT + 1B action DiT).
    Fastwam,
    /// Motus (video / action / understanding experts, RoboTwin 2.0).
    Motus,
}

impl ModelArg {
    pub fn id(&self) -> ModelId {
        match self {
            ModelArg::Cosmos => ModelId::Cosmos,
            ModelArg::Fastwam => ModelId::Fastwam,
            ModelArg::Motus => ModelId::Motus,
        }
    }
}

/// `--size`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SizeArg {
    /// The golden configs' widths and depth (4 layers): seconds on a CPU.
    Small,
    /// The golden widths at 8 layers (the embedded default).
    Tiny,
    /// The released architecture (billions of parameters: a GPU and bf16 for timing).
    Full,
}

impl SizeArg {
    pub fn size(&self) -> Size {
        match self {
            SizeArg::Small => Size::Small,
            SizeArg::Tiny => Size::Tiny,
            SizeArg::Full => Size::Full,
        }
    }
}

/// `--dtype`: weight / compute dtype.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DtypeArg {
    F32,
    Bf16,
}

impl DtypeArg {
    pub fn dtype(&self) -> DType {
        match self {
            DtypeArg::F32 => DType::F32,
            DtypeArg::Bf16 => DType::BF16,
        }
    }

    pub fn as_str(&self) -> &'static str {
        match self {
            DtypeArg::F32 => "f32",
            DtypeArg::Bf16 => "bf16",
        }
    }
}

/// What `verify` can check: the three WAMs and their encoders.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum VerifyTarget {
    Cosmos,
    Fastwam,
    Motus,
    /// Wan2.1 VAE (Cosmos Policy's tokenizer).
    Vae21,
    /// Wan2.2 VAE (Fast-WAM, Motus).
    Vae22,
    /// Wan's umT5 text encoder (Fast-WAM, Motus); reads the folder's Wan-format files.
    Umt5,
    /// Qwen3-VL vision-language encoder (Motus's VLM).
    Qwen3vl,
}

impl VerifyTarget {
    pub fn as_str(&self) -> &'static str {
        match self {
            VerifyTarget::Cosmos => "cosmos",
            VerifyTarget::Fastwam => "fastwam",
            VerifyTarget::Motus => "motus",
            VerifyTarget::Vae21 => "vae21",
            VerifyTarget::Vae22 => "vae22",
            VerifyTarget::Umt5 => "umt5",
            VerifyTarget::Qwen3vl => "qwen3vl",
        }
    }
}

/// Runs a parsed command; `Ok(code)` is the process exit status.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    // WAMACHINE_FUSED: which fused CUDA kernel families run, for every command (the GPU script
    // turns off a family whose correctness check failed on the card)
    wamachine_core::nn::fused::configure_from_env().map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Act(args) => act::run(args),
        Command::Inspect(args) => inspect::run(args),
        Command::Verify(args) => verify::run(args),
    }
}

/// A command-line parse error as one line: clap's message with its hints, without the usage
/// block (`--help` shows that).
pub fn one_line_usage_error(err: &clap::Error) -> String {
    let text = err.render().to_string();
    let parts: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("Usage:") && !l.starts_with("For more information"))
        .collect();
    let mut line = parts.join("; ");
    if !line.starts_with("error:") {
        line = format!("error: {line}");
    }
    format!("{line} (see `wamachine --help`)")
}
