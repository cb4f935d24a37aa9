//! Trains the tiny Cosmos-architecture model on the reacher task and writes
//! `OUT/weights.safetensors`, `OUT/config.json` and `OUT/train.json` (recipe, loss curve).
//!
//! `train-tiny --out DIR [--train JSON] [--tiny JSON] [--device cpu|cuda]`: the JSON objects
//! override fields of `TrainConfig::shipped()` and `TinySpec::shipped()`; `cuda` needs the
//! `cuda` feature.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use wamachine_sim::tiny::policy::{weights_path, ModelFile};
use wamachine_sim::tiny::{train, TinySpec, TrainConfig};
use wamachine_sim::TaskConfig;

fn merge<T: serde::Serialize + serde::de::DeserializeOwned>(base: T, over: Option<&str>) -> Result<T> {
    let mut v = serde_json::to_value(base)?;
    if let Some(over) = over {
        let over: serde_json::Value = serde_json::from_str(over).context("override is not JSON")?;
        for (k, x) in over.as_object().context("override must be a JSON object")? {
            v[k] = x.clone();
        }
    }
    Ok(serde_json::from_value(v)?)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut out, mut train_over, mut tiny_over, mut device) = (None, None, None, Device::Cpu);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let val = it.next().with_context(|| format!("{a} needs a value"))?;
        match a.as_str() {
            "--out" => out = Some(PathBuf::from(val)),
            "--train" => train_over = Some(val.clone()),
            "--tiny" => tiny_over = Some(val.clone()),
            "--device" => {
                device = match val.as_str() {
                    "cpu" => Device::Cpu,
                    "cuda" => Device::new_cuda(0)?,
                    other => bail!("unknown device {other}"),
                }
            }
            other => bail!("unknown argument {other}"),
        }
    }
    let out = out.context("--out DIR is required")?;
    let task = TaskConfig::reacher();
    let tc: TrainConfig = merge(TrainConfig::shipped(), train_over.as_deref())?;
    let tiny: TinySpec = merge(TinySpec::shipped(), tiny_over.as_deref())?;
    std::fs::create_dir_all(&out)?;
    eprintln!(
        "train-tiny: {:?}, {} CPU threads, recipe {}",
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
    model.varmap.save(weights_path(&out))?;
    std::fs::write(
        out.join("config.json"),
        serde_json::to_string_pretty(&ModelFile { task, tiny, stats: report.stats.clone() })?,
    )?;
    std::fs::write(out.join("train.json"), serde_json::to_string_pretty(&report)?)?;
    eprintln!(
        "train-tiny: {} parameters, {} samples, {:.0} s -> {}",
        report.parameters,
        report.samples,
        report.seconds,
        out.display()
    );
    Ok(())
}
