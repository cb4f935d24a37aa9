//! `wamachine serve`: one model on one device behind openpi's websocket protocol
//! (`wamachine-serve`), stateful per connection.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use candle_core::Device;
use clap::ValueEnum;
use wamachine_policy::build::{self, BuildOptions};
use wamachine_serve::wire::Value;
use wamachine_serve::{Server, ServerConfig};
use wamachine_sim::fastwam::FastWamModel;
use wamachine_sim::motus::MotusModel;
use wamachine_sim::tiny::eval::TrainedModel;
use wamachine_sim::tiny::TinyModel;
use wamachine_sim::world::Goal;
use wamachine_stateful::{Mode, Profile};

use super::{DtypeArg, ModelArg, SizeArg};

/// `--mode`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ServeMode {
    /// Every replan from fresh noise, all steps, all layers.
    Native,
    /// Trajectory Remapping, Observation Rebinding and Residual Rescaling per the profile.
    Stateful,
}

impl ServeMode {
    fn mode(&self) -> Mode {
        match self {
            ServeMode::Native => Mode::Native,
            ServeMode::Stateful => Mode::Stateful,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Architecture (not with --model-dir).
    #[arg(long, value_enum, required_unless_present = "model_dir")]
    pub model: Option<ModelArg>,
    /// `tiny` / `small`: embedded LIBERO-layout configs with seeded random weights (no
    /// download); `full`: the released architecture (seeded random weights unless --checkpoint).
    #[arg(long, value_enum, default_value = "tiny")]
    pub size: SizeArg,
    /// Real weights: a checkpoint file or a Hugging Face repo `owner/name[:file]` (downloaded
    /// when the network is there, else taken from the local cache).
    #[arg(long, value_name = "PATH|HF-ID")]
    pub checkpoint: Option<String>,
    /// Serve a trained model folder with its own cameras, state and instructions; its profile
    /// file names the architecture: `tiny.toml` the Cosmos reacher (models/tiny), `fastwam.toml`
    /// the Fast-WAM-IDM reacher (a `train-fastwam` folder), `motus.toml` the Motus reacher (a
    /// `train-motus` folder).
    #[arg(long, value_name = "DIR", conflicts_with_all = ["model", "checkpoint"])]
    pub model_dir: Option<PathBuf>,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// `cpu`, `cuda` or `cuda:N` (CUDA needs a `--features cuda` build).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: DtypeArg,
    #[arg(long, value_enum, default_value = "stateful")]
    pub mode: ServeMode,
    /// Profile override `key=value` (repeatable), as for `bench`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Requests planned at once on the device.
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,
    /// Requests that may wait for the model; more are refused with a text frame.
    #[arg(long, default_value_t = 64)]
    pub queue: usize,
    /// A new episode starts when an observation's OR consistency score against the previous one
    /// reaches this factor of the profile's τ (0: never).
    #[arg(long, default_value_t = 4.0, value_name = "FACTOR")]
    pub episode_jump: f64,
    /// The instruction of requests without a prompt (default: the model's first reacher goal
    /// with --model-dir, else a generic task).
    #[arg(long)]
    pub default_prompt: Option<String>,
    /// Seed of the weights and of the per-(episode, replan) noise.
    #[arg(long, default_value_t = 195)]
    pub seed: u64,
    /// Largest request taken, in MiB.
    #[arg(long, default_value_t = 256)]
    pub max_message_mib: usize,
}

pub fn run(args: ServeArgs) -> Result<ExitCode> {
    let device = wamachine_core::device::parse(&args.device).context("--device")?;
    if args.concurrency == 0 {
        anyhow::bail!("--concurrency must be at least 1");
    }
    if args.episode_jump.is_nan() || args.episode_jump < 0.0 {
        anyhow::bail!("--episode-jump must be a factor ≥ 0 (0: off), got {}", args.episode_jump);
    }
    let (mut policy, mut info, default_prompt) = match &args.model_dir {
        Some(dir) => {
            let (model, architecture, profile_path) =
                trained_folder(dir, &device).with_context(|| format!("loading {}", dir.display()))?;
            eprintln!("serve: the trained {architecture} model {} ({})", dir.display(), model.size_label());
            let profile =
                Profile::from_file(&profile_path).with_context(|| format!("the profile {}", profile_path.display()))?;
            let policy = model.policy(profile, args.seed)?;
            let info = vec![
                ("model".to_string(), Value::Str(architecture.into())),
                ("size".to_string(), Value::Str(model.size_label())),
                ("model_dir".to_string(), Value::Str(dir.display().to_string())),
            ];
            (policy, info, Goal::ALL[0].instruction().to_string())
        }
        None => {
            let id = args.model.context("--model")?.id();
            let opts = BuildOptions {
                size: args.size.size(),
                device: device.clone(),
                dtype: args.dtype.dtype(),
                checkpoint: args.checkpoint.clone(),
                config: None,
                seed: args.seed,
                cuda_graphs: true,
            };
            eprintln!("serve: building {} ({id}), size {} on {}", id.title(), opts.size.as_str(), args.device);
            let built = build::any(id, &opts).with_context(|| format!("building {id}"))?;
            eprintln!("serve: {}, {}", built.label, built.weights);
            for note in &built.notes {
                eprintln!("serve:   {note}");
            }
            let info = vec![
                ("model".to_string(), Value::Str(id.as_str().into())),
                ("size".to_string(), Value::Str(opts.size.as_str().into())),
                ("weights".to_string(), Value::Str(built.weights.to_string())),
            ];
            (built.policy, info, "do the task".to_string())
        }
    };
    let mut profile = policy.profile().clone().with_mode(args.mode.mode());
    profile
        .apply_overrides(args.sets.iter().map(String::as_str))
        .with_context(|| format!("profile overrides `{}`", args.sets.join("` `")))?;
    policy.set_profile(profile)?;
    info.extend([
        ("mode".to_string(), Value::Str(args.mode.mode().key().into())),
        ("device".to_string(), Value::Str(args.device.clone())),
        ("dtype".to_string(), Value::Str(args.dtype.as_str().into())),
    ]);
    let config = ServerConfig {
        max_message_bytes: args.max_message_mib << 20,
        concurrency: args.concurrency,
        queue_limit: args.queue,
        keepalive: Duration::from_secs(20),
        default_prompt: args.default_prompt.clone().unwrap_or(default_prompt),
        episode_jump: (args.episode_jump > 0.0).then_some(args.episode_jump),
    };
    eprintln!("serve: warming up (one replan of a synthetic observation)");
    let server = Server::new(policy, info, config).map_err(anyhow::Error::msg)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let address = format!("{}:{}", args.host, args.port);
        let listener =
            tokio::net::TcpListener::bind(&address).await.with_context(|| format!("listening on {address}"))?;
        eprintln!(
            "serve: listening on ws://{} (mode {}, {} model slot(s), GET /healthz, GET /metrics)",
            listener.local_addr()?,
            args.mode.mode().key(),
            args.concurrency
        );
        server.run(listener).await.context("serving")
    })?;
    Ok(ExitCode::SUCCESS)
}

/// The trained model of `dir`, its architecture and its profile file, told apart by which
/// profile the folder holds.
fn trained_folder(dir: &Path, device: &Device) -> Result<(Box<dyn TrainedModel>, &'static str, PathBuf)> {
    let err = |e: wamachine_policy::PolicyError| anyhow::anyhow!("{e}");
    let found: Vec<&str> =
        ["tiny.toml", "fastwam.toml", "motus.toml"].into_iter().filter(|name| dir.join(name).is_file()).collect();
    let model: (Box<dyn TrainedModel>, &'static str) = match found.as_slice() {
        ["tiny.toml"] => (Box::new(TinyModel::load(dir, device).map_err(err)?), "cosmos"),
        ["fastwam.toml"] => (Box::new(FastWamModel::load(dir, device).map_err(err)?), "fastwam"),
        ["motus.toml"] => (Box::new(MotusModel::load(dir, device).map_err(err)?), "motus"),
        [] => anyhow::bail!(
            "no profile in the folder: tiny.toml (the Cosmos reacher), fastwam.toml (the Fast-WAM-IDM reacher) or motus.toml (the Motus reacher) names its architecture"
        ),
        several => anyhow::bail!("the folder holds several profiles ({}): keep the one of its model", several.join(", ")),
    };
    Ok((model.0, model.1, dir.join(found[0])))
}
