//! Command line and the section driver: the sections run in a fixed order (kernels, gemm,
//! profile, guard, o2a), each writes its part of the JSON report, and the report is saved after
//! every section and every model, so a later failure keeps what came before.

use anyhow::{bail, Context, Result};
use candle_core::Device;
use serde_json::{json, Value};
use wamachine_core::cuda;
use wamachine_core::nn::fused;

use crate::gemm::gemm;
use crate::guard::{guard_cosmos, guard_fastwam, guard_motus};
use crate::kernels::kernels;
use crate::models::{profile_cosmos, profile_fastwam, profile_motus, summary_line};
use crate::o2a::o2a;
use crate::timing::GIB;
use crate::vae;

pub struct Opts {
    kernels: bool,
    profile: bool,
    guard: bool,
    o2a: bool,
    gemm: bool,
    vae_guard: bool,
    vae_timing: bool,
    pub models: Vec<String>,
    pub reps: usize,
    pub baseline_reps: usize,
    pub golden: String,
    pub json: Option<String>,
}

fn parse_args() -> Result<Opts> {
    let mut o = Opts {
        kernels: false,
        profile: false,
        guard: false,
        o2a: false,
        gemm: false,
        vae_guard: false,
        vae_timing: false,
        models: vec!["cosmos".into(), "fastwam".into(), "motus".into()],
        reps: 7,
        baseline_reps: 2,
        golden: "tests/golden".into(),
        json: None,
    };
    let mut any = false;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = || args.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "kernels" => (o.kernels, any) = (true, true),
            "profile" => (o.profile, any) = (true, true),
            "guard" => (o.guard, any) = (true, true),
            "o2a" => (o.o2a, any) = (true, true),
            "gemm" => (o.gemm, any) = (true, true),
            "vae" => (o.vae_guard, o.vae_timing, any) = (true, true, true),
            "vae_timing" => (o.vae_timing, any) = (true, true),
            "all" => (o.kernels, o.profile, o.guard, any) = (true, true, true, true),
            "--models" => o.models = val()?.split(',').map(str::to_string).collect(),
            "--reps" => o.reps = val()?.parse()?,
            "--baseline-reps" => o.baseline_reps = val()?.parse()?,
            "--golden" => o.golden = val()?,
            "--json" => o.json = Some(val()?),
            "--bench" => {} // passed by `cargo bench`
            other => bail!("unknown argument {other}"),
        }
    }
    if !any {
        (o.kernels, o.profile, o.guard) = (true, true, true);
    }
    Ok(o)
}

pub fn main() -> Result<()> {
    let opts = parse_args()?;
    fused::configure_from_env().map_err(anyhow::Error::msg)?;
    let dev = Device::new_cuda(0)?;
    cuda::keep_pool_memory(&dev)?;
    let name = wamachine_core::device::describe(&dev);
    let mem = cuda::memory(&dev)?;
    println!(
        "device {name}, {:.1} GiB total; fused kernels enabled: {:?}",
        mem.device_total_bytes as f64 / GIB,
        fused::enabled().iter().map(|k| k.name()).collect::<Vec<_>>()
    );
    let mut report = json!({ "device": name, "date_utc": utc_now(), "kernels": [], "models": {}, "guard": {} });
    let mut summary: Vec<String> = Vec::new();
    if opts.kernels {
        match kernels(&dev) {
            Ok((rows, failed)) => {
                summary.push(format!("kernel checks: {} cases, {} failed", rows.len(), failed.len()));
                for k in &failed {
                    println!("  disabling {} for the profile (its check failed)", k.name());
                    fused::set_enabled(*k, false);
                }
                report["kernels"] = Value::Array(rows);
                report["kernels_disabled"] = json!(failed.iter().map(|k| k.name()).collect::<Vec<_>>());
            }
            Err(e) => {
                println!("KERNEL CHECKS FAILED TO RUN: {e:#}");
                report["kernels_error"] = json!(format!("{e:#}"));
            }
        }
        save(&opts, &report)?;
    }
    if opts.gemm {
        match gemm(&dev) {
            Ok(rows) => report["gemm"] = Value::Array(rows),
            Err(e) => {
                println!("GEMM TABLE FAILED: {e:#}");
                report["gemm_error"] = json!(format!("{e:#}"));
            }
        }
        save(&opts, &report)?;
    }
    if opts.profile {
        let section = PerModel { key: "models", failed: "PROFILE", prefix: "", ok_line: |_, m, v| summary_line(m, v) };
        per_model(&opts, &mut report, &mut summary, section, |m| {
            let r = match m {
                "cosmos" => profile_cosmos(&dev, &opts),
                "fastwam" => profile_fastwam(&dev, &opts),
                "motus" => profile_motus(&dev, &opts),
                other => Err(anyhow::anyhow!("unknown model {other}")),
            };
            // the next model starts with every fused kernel on
            fused::set_all(true);
            r
        })?;
    }
    if opts.guard {
        let section = PerModel { key: "guard", failed: "GUARD", prefix: "guard ", ok_line: compact_line };
        per_model(&opts, &mut report, &mut summary, section, |m| match m {
            "cosmos" => guard_cosmos(&dev, &opts.golden),
            "fastwam" => guard_fastwam(&dev, &opts.golden),
            "motus" => guard_motus(&dev, &opts.golden),
            other => Err(anyhow::anyhow!("unknown model {other}")),
        })?;
    }
    if opts.o2a {
        let section = PerModel { key: "o2a", failed: "O2A", prefix: "o2a ", ok_line: compact_line };
        per_model(&opts, &mut report, &mut summary, section, |m| o2a(&dev, m, &opts))?;
    }
    let vae_sections: [(bool, &str, &VaeSection); 2] = [
        (opts.vae_guard, "vae_guard", &|| vae::guard(&dev, &opts.golden)),
        (opts.vae_timing, "vae_timing", &|| vae::timing(&dev, opts.reps, opts.baseline_reps)),
    ];
    for (on, key, run) in vae_sections {
        if !on {
            continue;
        }
        match run() {
            Ok(v) => report[key] = v,
            Err(e) => {
                println!("{key} FAILED: {e:#}");
                summary.push(format!("{key}: FAILED {e:#}"));
                report[format!("{key}_error")] = json!(format!("{e:#}"));
            }
        }
        save(&opts, &report)?;
    }
    println!("\n==== summary ({name})");
    for s in &summary {
        println!("{s}");
    }
    Ok(())
}

/// One part of the `vae` section: its report value.
type VaeSection<'a> = dyn Fn() -> Result<Value> + 'a;

/// A section that runs once per model of `--models`.
struct PerModel {
    /// The report's key of the section: `report[key][model]`.
    key: &'static str,
    /// Printed as `{failed} {model} FAILED: {error}`.
    failed: &'static str,
    /// Starts the model's summary line when it fails (`{prefix}{model}: FAILED {error}`).
    prefix: &'static str,
    /// The model's summary line from `(prefix, model, value)` when it succeeds.
    ok_line: fn(&str, &str, &Value) -> String,
}

/// Runs `f` on each model of `--models`: its value (or error) goes to `report[key][model]` and
/// one line to `summary`, and the report is saved after each model.
fn per_model(
    opts: &Opts,
    report: &mut Value,
    summary: &mut Vec<String>,
    section: PerModel,
    mut f: impl FnMut(&str) -> Result<Value>,
) -> Result<()> {
    let PerModel { key, failed, prefix, ok_line } = section;
    for m in &opts.models {
        match f(m) {
            Ok(v) => {
                summary.push(ok_line(prefix, m, &v));
                report[key][m.as_str()] = v;
            }
            Err(e) => {
                println!("{failed} {m} FAILED: {e:#}");
                report[key][m.as_str()] = json!({ "error": format!("{e:#}") });
                summary.push(format!("{prefix}{m}: FAILED {e}"));
            }
        }
        save(opts, report)?;
    }
    Ok(())
}

/// `{prefix}{model}: name value, …` over the numbers of `v`.
fn compact_line(prefix: &str, model: &str, v: &Value) -> String {
    format!("{prefix}{model}: {}", compact(v))
}

fn save(opts: &Opts, report: &Value) -> Result<()> {
    if let Some(p) = &opts.json {
        std::fs::write(p, serde_json::to_string_pretty(report)?)?;
    }
    Ok(())
}

fn utc_now() -> String {
    let s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    format!("unix {s}")
}

fn compact(v: &Value) -> String {
    match v {
        Value::Object(m) => {
            m.iter().filter_map(|(k, v)| v.as_f64().map(|x| format!("{k} {x:.2e}"))).collect::<Vec<_>>().join(", ")
        }
        _ => v.to_string(),
    }
}
