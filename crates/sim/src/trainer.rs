//! The trainer binaries of the video-and-action models, `train-fastwam` and `train-motus`: one
//! driver ([`main`]) over the model's [`TrainerSpec`].
//!
//! `train-ID --out DIR [--init PREV] [--train JSON] [--spec JSON] [--device cpu|cuda]` trains
//! the model and writes `OUT/weights.safetensors` (the official key names), `OUT/config.json`
//! and `OUT/train.json` (one report per run: recipe, loss curve), and the profile `OUT/ID.toml`
//! (L ≥ 4) unless the folder already has one. `--init` continues from `PREV/weights.safetensors`
//! (the spec of `PREV/config.json`) and appends to `PREV/train.json`; the JSON objects override
//! fields of the shipped recipe and spec; `cuda` needs the `cuda` feature.

use std::path::Path;

use anyhow::anyhow;
use candle_core::Device;
use candle_nn::VarMap;
use serde::de::DeserializeOwned;
use serde::Serialize;
use wamachine_policy::dct::LatentStats;

use crate::clip_training::{LossPoint, RunReport};
use crate::config::TaskConfig;
use crate::folder::ModelFolder;
use crate::tiny::train::TrainError;
use crate::trainer_args::{self, TrainerArgs};
use crate::training::{read_log, with_json_overrides, Recipe};

/// The spec of a model a trainer binary trains (its `--spec`, `Default` the shipped size), and
/// what the binary reads and writes with it.
pub trait TrainerSpec: Default + Clone + Serialize + DeserializeOwned {
    /// The model's id: the binary `train-ID`, the folder's profile `ID.toml`.
    const ID: &'static str;
    /// The spec type's name, for `--help`.
    const NAME: &'static str;
    /// The recipe of `--train`.
    type Recipe: Recipe;
    /// A run's report, one entry of `train.json`.
    type Report: Serialize + DeserializeOwned;
    /// The folder's `config.json`.
    type File: ModelFolder;

    /// The shipped recipe.
    fn shipped_recipe() -> Self::Recipe;
    /// A short size label, e.g. `V64-A48-L30`.
    fn size_label(&self) -> String;
    /// The folder's profile of a model of this spec on `task`.
    fn profile_toml(&self, task: &TaskConfig) -> Result<String, String>;
    /// Trains a model of this spec by `recipe`; `progress` sees every loss-curve point.
    fn train(
        &self,
        task: &TaskConfig,
        recipe: &Self::Recipe,
        device: &Device,
        progress: impl FnMut(&LossPoint),
    ) -> Result<(VarMap, Self::Report), TrainError>;
    /// The run's part of a report.
    fn run(report: &Self::Report) -> &RunReport;
    /// The `config.json` of a model of this spec trained on `task`.
    fn file(self, task: TaskConfig, stats: LatentStats) -> Self::File;
    /// The spec of a folder's `config.json`.
    fn of_file(file: Self::File) -> Self;
}

const FLAGS: [&str; 5] = ["--out", "--init", "--train", "--spec", "--device"];

/// The trainer binary of `S` (module docs) on this process's command line.
pub fn main<S: TrainerSpec>() -> anyhow::Result<()> {
    let bin = format!("train-{}", S::ID);
    let Some(args) = trainer_args::from_env(&FLAGS, &usage::<S>(&bin)).map_err(|e| anyhow!(e))? else {
        return Ok(());
    };
    let device = args.device().map_err(|e| anyhow!(e))?;
    let out = args.out().map_err(|e| anyhow!(e))?;
    let task = TaskConfig::reacher();
    let (spec, recipe, log) = inputs::<S>(&args)?;
    std::fs::create_dir_all(&out)?;
    write_profile(&bin, &out, &spec, &task)?;
    eprintln!(
        "{bin}: {} ({}), {:?}, {} CPU threads, recipe {}",
        spec.size_label(),
        serde_json::to_string(&spec)?,
        device,
        candle_core::utils::get_num_threads(),
        serde_json::to_string(&recipe)?
    );
    let (varmap, report) = spec.train(&task, &recipe, &device, |p| {
        eprintln!(
            "step {:>6}  loss {:.5}  video {:.5}  action {:.5}  lr {:.2e}  {:.0} s",
            p.step, p.loss, p.video, p.action, p.lr, p.seconds
        )
    })?;
    let run = S::run(&report);
    let summary = format!(
        "{bin}: {} parameters, {} clips, {:.0} s ({:.3} s/step) -> {}",
        run.parameters,
        run.clips,
        run.seconds,
        run.seconds_per_step,
        out.display()
    );
    let file = spec.file(task, run.stats.clone());
    save::<S>(&out, &varmap, &file, log, report)?;
    eprintln!("{summary}");
    Ok(())
}

/// The text of `--help`.
fn usage<S: TrainerSpec>(bin: &str) -> String {
    format!(
        "{bin} --out DIR [--init PREV] [--train JSON] [--spec JSON] [--device cpu|cuda]
  --init PREV: continue from PREV/weights.safetensors (the spec of PREV/config.json), appending to PREV/train.json
  --train / --spec: JSON objects overriding fields of TrainConfig::shipped() / {}::shipped()",
        S::NAME
    )
}

/// Writes the profile `OUT/ID.toml` of `spec` unless the folder has one; a spec without a
/// profile (L < 4) is said and trained all the same.
fn write_profile<S: TrainerSpec>(bin: &str, out: &Path, spec: &S, task: &TaskConfig) -> std::io::Result<()> {
    let profile = out.join(format!("{}.toml", S::ID));
    if profile.exists() {
        return Ok(());
    }
    match spec.profile_toml(task) {
        Ok(text) => std::fs::write(&profile, text),
        Err(e) => {
            eprintln!("{bin}: no profile written ({e})");
            Ok(())
        }
    }
}

/// Writes the trained folder `out`: the weights of `varmap`, `file` as `config.json`, and the
/// training log `log` with the run's `report` appended as `train.json`.
fn save<S: TrainerSpec>(
    out: &Path,
    varmap: &VarMap,
    file: &S::File,
    mut log: Vec<S::Report>,
    report: S::Report,
) -> anyhow::Result<()> {
    varmap.save(S::File::weights(out))?;
    std::fs::write(out.join("config.json"), serde_json::to_string_pretty(file)?)?;
    log.push(report);
    std::fs::write(out.join("train.json"), serde_json::to_string_pretty(&log)?)?;
    Ok(())
}

/// The spec, the recipe and the training log the run continues: the shipped spec and an empty
/// log, or `--init`'s, under the overrides of `--spec` and `--train`.
fn inputs<S: TrainerSpec>(args: &TrainerArgs) -> anyhow::Result<(S, S::Recipe, Vec<S::Report>)> {
    let mut recipe =
        with_json_overrides(S::shipped_recipe(), args.get("--train"), "--train").map_err(|e| anyhow!(e))?;
    let (spec, log) = match args.path("--init") {
        None => (S::default(), Vec::new()),
        Some(prev) => continued::<S>(&prev, &mut recipe).map_err(|e| anyhow!("--init: {e}"))?,
    };
    let spec = with_json_overrides(spec, args.get("--spec"), "--spec").map_err(|e| anyhow!(e))?;
    Ok((spec, recipe, log))
}

/// The spec and log of the folder `prev`, the recipe set to start from its weights.
fn continued<S: TrainerSpec>(prev: &Path, recipe: &mut S::Recipe) -> Result<(S, Vec<S::Report>), String> {
    let file = S::File::read(prev).map_err(|e| e.to_string())?;
    recipe.continue_from(&S::File::weights(prev));
    Ok((S::of_file(file), read_log(prev)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastwam::FastWamSpec;
    use crate::motus::MotusSpec;
    use wamachine_stateful::Profile;

    #[test]
    fn the_help_names_the_binary_and_its_spec() {
        let help = usage::<MotusSpec>("train-motus");
        assert!(help.starts_with("train-motus --out DIR [--init PREV] [--train JSON] [--spec JSON]"), "{help}");
        assert!(help.ends_with("TrainConfig::shipped() / MotusSpec::shipped()"), "{help}");
        assert!(usage::<FastWamSpec>("train-fastwam").ends_with("/ FastWamSpec::shipped()"));
    }

    #[test]
    fn the_shipped_folders_hold_the_profiles_the_trainers_write() {
        fn shipped<S: TrainerSpec>(folder: &str) {
            let text = S::default().profile_toml(&TaskConfig::reacher()).unwrap();
            Profile::from_model_toml(&text).unwrap();
            let path = format!("{}/../../models/{folder}/{}.toml", env!("CARGO_MANIFEST_DIR"), S::ID);
            assert_eq!(std::fs::read_to_string(&path).unwrap(), text, "regenerate {path}");
        }
        shipped::<FastWamSpec>("fastwam-reacher");
        shipped::<MotusSpec>("motus-reacher");
    }
}
