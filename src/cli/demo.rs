//! `wamachine demo`: the main job on embedded defaults, no download — a short closed-loop
//! episode in the synthetic environment, native then stateful, with a progress bar and the
//! result table.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::ValueEnum;
use wamachine_stateful::Mode;

use super::bench::progress_bar;
use super::report;
use super::run::{run_modes, ExecutionArg, RunOptions};
use super::zoo::{self, AnyModel, BuildOptions, ModelId, Size};

/// Which model(s) the demo runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DemoModel {
    Cosmos,
    Fastwam,
    Motus,
    /// The three, one after the other.
    All,
}

impl DemoModel {
    fn ids(&self) -> Vec<ModelId> {
        match self {
            DemoModel::Cosmos => vec![ModelId::Cosmos],
            DemoModel::Fastwam => vec![ModelId::Fastwam],
            DemoModel::Motus => vec![ModelId::Motus],
            DemoModel::All => ModelId::ALL.to_vec(),
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Model to run.
    #[arg(long, value_enum, default_value = "all")]
    model: DemoModel,
    /// Replans of the episode.
    #[arg(long, default_value_t = 16)]
    replans: usize,
    /// Seed of the weights, the environment and the noise.
    #[arg(long, default_value_t = 195)]
    seed: u64,
    /// `cpu`, `cuda` or `cuda:N`.
    #[arg(long, default_value = "cpu")]
    device: String,
}

/// The embedded default of an architecture: seeded random weights at the tiny size.
///
/// Cosmos's default becomes the tiny *trained* model (crates/sim, `models/tiny/`) once it is
/// shipped with the binary: replace the `ModelId::Cosmos` arm by its loader, e.g.
/// `ModelId::Cosmos => tiny_trained(device)`.
fn default_model(id: ModelId, device: &candle_core::Device, seed: u64) -> Result<AnyModel> {
    let opts = BuildOptions {
        model: id,
        size: Size::Tiny,
        device: device.clone(),
        dtype: candle_core::DType::F32,
        checkpoint: None,
        config: None,
        seed,
    };
    zoo::build(&opts)
}

pub fn run(args: DemoArgs) -> Result<ExitCode> {
    let started = Instant::now();
    let device = wamachine_core::device::parse(&args.device).context("--device")?;
    if args.replans == 0 {
        anyhow::bail!("--replans must be at least 1");
    }
    let ids = args.model.ids();
    let modes = [Mode::Native, Mode::Stateful];
    println!(
        "wamachine demo: {} replans of a closed-loop episode in the synthetic environment, native then stateful",
        args.replans
    );
    println!(
        "  embedded tiny models with seeded random weights (no download); device {} ({}); DiT time = {}",
        report::device_name(&device),
        report::card(&device),
        super::clock::describe(&device)
    );
    println!("  RMSE: stateful actions against the native replan of the same observation and noise (untimed)");
    let opts = RunOptions {
        replans: args.replans,
        episodes: 1,
        seed: args.seed,
        execution: ExecutionArg::Sync,
        exec_ms: 0.0,
        compare_native: true,
        warmup: 1,
    };
    let bar = progress_bar((ids.len() * modes.len() * args.replans) as u64);
    let mut done = 0u64;
    for id in ids {
        bar.set_message(format!("building {id}"));
        let model = default_model(id, &device, args.seed).with_context(|| format!("building the {id} demo model"))?;
        let header = format!("{} ({id}, tiny: {})", id.title(), model.label());
        let notes = model.notes().to_vec();
        let base = done;
        let runs = run_modes(model, &modes, &opts, &mut |mode, r| {
            let offset = if mode == Mode::Native { 0 } else { args.replans as u64 };
            bar.set_position(base + offset + r as u64);
            bar.set_message(format!("{id} {} replan {r}/{}", mode.key(), args.replans));
        })?;
        done += (modes.len() * args.replans) as u64;
        bar.suspend(|| {
            println!();
            println!("{header}");
            for n in &notes {
                println!("  {n}");
            }
            print!("{}", report::demo_table(&runs));
            if let Some(s) = runs.iter().find(|r| r.mode == Mode::Stateful) {
                println!("  stateful paths: {}", report::paths_line(s));
            }
        });
    }
    bar.finish_and_clear();
    println!();
    println!("done in {:.1} s (wall)", started.elapsed().as_secs_f64());
    Ok(ExitCode::SUCCESS)
}
