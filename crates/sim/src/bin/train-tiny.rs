//! Trains the tiny Cosmos-architecture model on the reacher task and writes
//! `OUT/weights.safetensors`, `OUT/config.json` and `OUT/train.json` (one report per stage:
//! recipe, loss curve).
//!
//! `train-tiny --out DIR [--stage K --init PREV] [--train JSON] [--tiny JSON] [--device cpu|cuda]`:
//! stage `K` of the shipped recipe (`TrainConfig::shipped_stage`); stages after the first
//! continue from `PREV/weights.safetensors` and append to `PREV/train.json`. The JSON objects
//! override fields of the stage's recipe and of `TinySpec::shipped()`; `cuda` needs the `cuda`
//! feature.

use anyhow::{anyhow, bail, Context, Result};
use wamachine_sim::tiny::ModelFile;
use wamachine_sim::tiny::{read_train_log, train, TinySpec, TrainConfig, SHIPPED_STAGES};
use wamachine_sim::trainer_args;
use wamachine_sim::training::{with_json_overrides, Recipe};
use wamachine_sim::{ModelFolder, TaskConfig};

const USAGE: &str = "train-tiny --out DIR [--stage K --init PREV] [--train JSON] [--tiny JSON] [--device cpu|cuda]
  --stage K:  stage K of the shipped recipe (1 = from the initialisation, the default)
  --init PREV: the previous stage's output directory (its weights and train.json), for K > 1
  --train / --tiny: JSON objects overriding fields of the stage's recipe / TinySpec::shipped()";

fn main() -> Result<()> {
    let flags = ["--out", "--stage", "--init", "--train", "--tiny", "--device"];
    let Some(args) = trainer_args::from_env(&flags, USAGE).map_err(|e| anyhow!(e))? else {
        return Ok(());
    };
    let device = args.device().map_err(|e| anyhow!(e))?;
    let out = args.out().map_err(|e| anyhow!(e))?;
    let init = args.path("--init");
    let stage: usize = match args.get("--stage") {
        Some(k) => k.parse().with_context(|| format!("--stage {k}: not a number"))?,
        None => 1,
    };
    let recipe = TrainConfig::shipped_stage(stage)
        .with_context(|| format!("--stage {stage}: the shipped recipe has stages 1..={SHIPPED_STAGES}"))?;
    let mut log = match (&init, stage) {
        (None, 1) => Vec::new(),
        (Some(prev), k) if k > 1 => read_train_log(prev).map_err(|e| anyhow!("--init: {e}"))?,
        (None, _) => bail!("--stage {stage} continues a previous stage: give its directory with --init"),
        (Some(_), _) => bail!("--init is for stages after the first"),
    };
    let task = TaskConfig::reacher();
    let mut tc: TrainConfig = with_json_overrides(recipe, args.get("--train"), "--train").map_err(|e| anyhow!(e))?;
    if let Some(prev) = &init {
        tc.continue_from(&ModelFile::weights(prev));
    }
    let tiny: TinySpec =
        with_json_overrides(TinySpec::shipped(), args.get("--tiny"), "--tiny").map_err(|e| anyhow!(e))?;
    std::fs::create_dir_all(&out)?;
    eprintln!(
        "train-tiny: stage {stage}, {:?}, {} CPU threads, recipe {}",
        device,
        candle_core::utils::get_num_threads(),
        serde_json::to_string(&tc)?
    );
    let (model, report) = train(&task, &tiny, &tc, &device, |p| {
        eprintln!(
            "step {:>6}  loss {:.5}  action-mse {:.5}  lr {:.2e}  {:.0} s",
            p.step, p.loss, p.action_mse, p.lr, p.seconds
        )
    })?;
    model.varmap.save(ModelFile::weights(&out))?;
    std::fs::write(
        out.join("config.json"),
        serde_json::to_string_pretty(&ModelFile { task, tiny, stats: report.stats.clone() })?,
    )?;
    let (parameters, samples, seconds) = (report.parameters, report.samples, report.seconds);
    log.push(report);
    std::fs::write(out.join("train.json"), serde_json::to_string_pretty(&log)?)?;
    eprintln!("train-tiny: {parameters} parameters, {samples} samples, {seconds:.0} s -> {}", out.display());
    Ok(())
}
