//! `wamachine verify --model M --golden DIR [--tol X] [--strict]`.

use super::VerifyTarget;
use anyhow::Context;
use std::path::PathBuf;
use std::process::ExitCode;
use wamachine_core::golden::{Golden, Report, Tolerances};

#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    /// Architecture of the golden folder.
    #[arg(long, value_enum)]
    model: VerifyTarget,
    /// Golden folder (config.json, io.safetensors, weights / official checkpoint).
    #[arg(long)]
    golden: PathBuf,
    /// Single-call tolerance (L2-relative); trajectory tolerance is scaled by the same factor.
    #[arg(long, default_value_t = 1e-5)]
    tol: f64,
    /// Also fail on tensors this build does not support yet.
    #[arg(long)]
    strict: bool,
}

pub fn run(args: VerifyArgs) -> anyhow::Result<ExitCode> {
    // umT5: CONVENTIONS.md — the Wan-format files are the real ones (`wan_io.safetensors`; the HF
    // `io.safetensors` beside it holds the same names and values)
    let golden = match args.model {
        VerifyTarget::Umt5 => Golden::open_with(&args.golden, "wan_io.safetensors"),
        _ => Golden::open(&args.golden),
    }
    .with_context(|| format!("opening golden folder {}", args.golden.display()))?;
    let mut report = Report::new(&golden, Tolerances { single: args.tol });
    let verified = match args.model {
        VerifyTarget::Cosmos => wamachine_cosmos::verify(&golden, &mut report),
        VerifyTarget::Fastwam => wamachine_fastwam::verify(&golden, &mut report),
        VerifyTarget::Motus => wamachine_motus::verify(&golden, &mut report),
        VerifyTarget::Vae21 | VerifyTarget::Vae22 => wamachine_vae::verify(&golden, &mut report),
        VerifyTarget::Umt5 => wamachine_text::verify(&golden, &mut report),
        VerifyTarget::Qwen3vl => wamachine_qwen3vl::verify(&golden, &mut report),
    };
    verified.with_context(|| format!("verifying {} against {}", args.model.as_str(), args.golden.display()))?;
    println!("wamachine verify --model {} --golden {}", args.model.as_str(), args.golden.display());
    println!("{report}");
    Ok(if report.success(args.strict) { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}
