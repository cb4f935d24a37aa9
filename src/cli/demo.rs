//! `wamachine demo`: the main job on shipped defaults, no download — a short closed-loop
//! episode, native then stateful, with a progress bar and the result table, every model on the
//! road (raw frames + state + instruction → actions). Cosmos runs the tiny trained model
//! (`models/tiny`) on the moving-target reacher's rendered frames (crates/sim); Fast-WAM and
//! Motus run tiny models with seeded random weights on synthetic camera frames.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::ValueEnum;
use wamachine_policy::build::{self, BuildOptions, ModelId, Size};
use wamachine_sim::tiny::eval::{evaluate_mode, EvalOptions};
use wamachine_sim::tiny::TinyModel;
use wamachine_sim::{EpisodeSpec, Split};
use wamachine_stateful::{Mode, Profile};

use super::bench::{cameras_line, progress_bar};
use super::report;
use super::run::{run_modes, ExecutionArg, ModeRun, RunOptions};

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
fn default_options(device: &candle_core::Device, seed: u64) -> BuildOptions {
    BuildOptions {
        size: Size::Tiny,
        device: device.clone(),
        dtype: candle_core::DType::F32,
        checkpoint: None,
        config: None,
        seed,
        cuda_graphs: true,
    }
}

/// A model's demo result: header, notes, the runs of every mode.
type DemoRun = (String, Vec<String>, Vec<ModeRun>);

/// Cosmos's demo: the tiny *trained* Cosmos-architecture model (`models/tiny`, crates/sim)
/// on one held-out episode of the moving-target reacher (the real task as the runtime's
/// observation source), native then stateful on the same seed and noise. `None` when the
/// shipped checkpoint is not there (then the demo falls back to seeded random weights).
fn trained_cosmos(
    args: &DemoArgs,
    device: &candle_core::Device,
    tick: &mut dyn FnMut(Mode, usize),
) -> Result<Option<DemoRun>> {
    let dir = super::eval::default_model_dir();
    if !dir.join("weights.safetensors").is_file() {
        return Ok(None);
    }
    let model = TinyModel::load(&dir, device)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("loading the tiny trained model from {}", dir.display()))?;
    let profile = Profile::from_file(dir.join("tiny.toml")).context("the tiny model's profile")?;
    let episode = args.seed % 1000;
    let opts = EvalOptions {
        split: Split::Heldout,
        first: episode,
        episodes: 1,
        seed: args.seed,
        modes: vec![Mode::Native, Mode::Stateful],
        compare_native: true,
        max_replans: args.replans,
        ..EvalOptions::default()
    };
    let mut runs = Vec::new();
    let mut lines = Vec::new();
    for &mode in &opts.modes {
        let r = evaluate_mode(&model, &profile, mode, &opts, |_| ())
            .with_context(|| format!("the tiny trained model, mode {}", mode.key()))?;
        tick(mode, r.report.replans);
        let outcome = match r.outcomes.first() {
            Some(o) if o.success => format!("reached and held the target after {} steps", o.steps),
            Some(o) => format!("failed (final distance {:.2})", o.final_distance),
            None => format!("stopped after {} replans (--replans)", r.report.replans),
        };
        lines.push(format!("{:<8} episode: {outcome}", mode.key()));
        runs.push(super::eval::mode_run(&r));
    }
    let file = model.file();
    let header = format!(
        "Cosmos Policy (cosmos, tiny: {} trained, {}) on the moving-target reacher, held-out episode {episode} ({:?} target)",
        file.tiny.size_label(),
        dir.display(),
        EpisodeSpec::of(Split::Heldout, episode).goal
    );
    let mut notes = vec![
        "weights trained on expert demonstrations (models/tiny/README.md); latents = block-DCT codes of the frames"
            .to_string(),
        format!(
            "observations: the reacher's rendered frames (primary, wrist {0}×{0}) and proprio",
            file.task.image_size
        ),
    ];
    notes.extend(lines);
    Ok(Some((header, notes, runs)))
}

pub fn run(args: DemoArgs) -> Result<ExitCode> {
    let started = Instant::now();
    let device = wamachine_core::device::parse(&args.device).context("--device")?;
    if args.replans == 0 {
        anyhow::bail!("--replans must be at least 1");
    }
    let ids = args.model.ids();
    let modes = [Mode::Native, Mode::Stateful];
    println!("wamachine demo: up to {} replans of a closed-loop episode per model, native then stateful", args.replans);
    println!(
        "  cosmos: the tiny trained model (models/tiny) on the moving-target reacher's rendered frames; fastwam, \
         motus: embedded tiny models with seeded random weights on synthetic camera frames (no download)"
    );
    println!(
        "  device {} ({}); DiT time = {}",
        wamachine_core::device::name(&device),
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
        let base = done;
        let mut tick = |mode: Mode, r: usize| {
            let offset = if mode == Mode::Native { 0 } else { args.replans as u64 };
            bar.set_position(base + offset + r as u64);
            bar.set_message(format!("{id} {} replan {r}/{}", mode.key(), args.replans));
        };
        let trained = if id == ModelId::Cosmos { trained_cosmos(&args, &device, &mut tick)? } else { None };
        let (header, notes, runs) = match trained {
            Some(t) => t,
            None => {
                let mut built = build::any(id, &default_options(&device, args.seed))
                    .with_context(|| format!("building the {id} demo model"))?;
                let header = format!("{} ({id}, tiny: {})", id.title(), built.label);
                let mut notes = built.notes.clone();
                notes.insert(0, format!("seeded random weights; synthetic frames: {}", cameras_line(&*built.policy)));
                let runs = run_modes(&mut *built.policy, &modes, &opts, &mut tick)?;
                (header, notes, runs.into_iter().map(|(run, _)| run).collect())
            }
        };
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
