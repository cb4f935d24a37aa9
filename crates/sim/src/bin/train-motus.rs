//! Trains the reacher Motus model (crates/sim/src/motus) and writes
//! `OUT/weights.safetensors` (official Motus denoiser key names, no VLM part), `OUT/config.json` and
//! `OUT/train.json` (one report per run: recipe, loss curve), and the profile `OUT/motus.toml`
//! (`motus::profile_toml`; L ≥ 4) unless the folder already has one.
//!
//! `train-motus --out DIR [--init PREV] [--train JSON] [--spec JSON] [--device cpu|cuda]`:
//! `--init` continues from `PREV/weights.safetensors` (same spec) and appends to
//! `PREV/train.json`; the JSON objects override fields of `TrainConfig::shipped()` and of
//! `MotusSpec::shipped()`; `cuda` needs the `cuda` feature.

use anyhow::{anyhow, Context, Result};
use wamachine_sim::motus::{profile_toml, train, MotusFile, MotusSpec, TrainConfig, TrainReport};
use wamachine_sim::trainer_args::{self, Command};
use wamachine_sim::training::{read_log, with_json_overrides};
use wamachine_sim::{ModelFolder, TaskConfig};

const USAGE: &str = "train-motus --out DIR [--init PREV] [--train JSON] [--spec JSON] [--device cpu|cuda]
  --init PREV: continue from PREV/weights.safetensors (the spec of PREV/config.json), appending to PREV/train.json
  --train / --spec: JSON objects overriding fields of TrainConfig::shipped() / MotusSpec::shipped()";

fn main() -> Result<()> {
    let flags = ["--out", "--init", "--train", "--spec", "--device"];
    let args = match trainer_args::parse(std::env::args().skip(1), &flags).map_err(|e| anyhow!(e))? {
        Command::Help => {
            println!("{USAGE}");
            return Ok(());
        }
        Command::Train(args) => args,
    };
    let device = args.device().map_err(|e| anyhow!(e))?;
    let out = args.path("--out").context("--out DIR is required")?;
    let init = args.path("--init");
    let task = TaskConfig::reacher();
    let mut tc: TrainConfig =
        with_json_overrides(TrainConfig::shipped(), args.get("--train"), "--train").map_err(|e| anyhow!(e))?;
    let (base_spec, mut log) = match &init {
        None => (MotusSpec::shipped(), Vec::new()),
        Some(prev) => {
            let file = MotusFile::read(prev).map_err(|e| anyhow!("--init: {e}"))?;
            tc.init = Some(MotusFile::weights(prev).display().to_string());
            (file.motus, read_log::<TrainReport>(prev).map_err(|e| anyhow!("--init: {e}"))?)
        }
    };
    let spec: MotusSpec = with_json_overrides(base_spec, args.get("--spec"), "--spec").map_err(|e| anyhow!(e))?;
    std::fs::create_dir_all(&out)?;
    let profile = out.join("motus.toml");
    if !profile.exists() {
        match profile_toml(&spec, &task) {
            Ok(text) => std::fs::write(&profile, text)?,
            Err(e) => eprintln!("train-motus: no profile written ({e})"),
        }
    }
    eprintln!(
        "train-motus: {} ({}), {:?}, {} CPU threads, recipe {}",
        spec.size_label(),
        serde_json::to_string(&spec)?,
        device,
        candle_core::utils::get_num_threads(),
        serde_json::to_string(&tc)?
    );
    let (model, report) = train(&task, &spec, &tc, &device, |p| {
        eprintln!(
            "step {:>6}  loss {:.5}  video {:.5}  action {:.5}  lr {:.2e}  {:.0} s",
            p.step, p.loss, p.video, p.action, p.lr, p.seconds
        )
    })?;
    model.varmap.save(MotusFile::weights(&out))?;
    let file = MotusFile { task, motus: spec, stats: report.run.stats.clone() };
    std::fs::write(out.join("config.json"), serde_json::to_string_pretty(&file)?)?;
    let (parameters, clips, seconds, per_step) =
        (report.run.parameters, report.run.clips, report.run.seconds, report.run.seconds_per_step);
    log.push(report);
    std::fs::write(out.join("train.json"), serde_json::to_string_pretty(&log)?)?;
    eprintln!(
        "train-motus: {parameters} parameters, {clips} clips, {seconds:.0} s ({per_step:.3} s/step) -> {}",
        out.display()
    );
    Ok(())
}
