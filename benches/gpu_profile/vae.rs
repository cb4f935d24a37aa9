//! The VAEs on the GPU: the accuracy guard of the fused paths (cuDNN convolutions, channel
//! norms) on the small golden configs, and encode / decode times at the models' full shapes
//! with the fused paths on and off (the candle composition), seeded random bf16 weights.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};
use wamachine_core::cuda;
use wamachine_core::golden::Golden;
use wamachine_core::nn::fused::{self, Kernel};
use wamachine_solver::SeededNoise;
use wamachine_vae::{load_golden, Config, WanVae};

use crate::timing::{gpu_ms, min, rel_err};
use crate::weights::device_vb;

/// The VAE kernel families this section switches.
const VAE_KERNELS: [Kernel; 2] = [Kernel::Conv, Kernel::ChannelNorm];

fn set_vae_kernels(on: bool) {
    for k in VAE_KERNELS {
        fused::set_enabled(k, on);
    }
}

/// Per golden (`vae21`, `vae22`) and case (`f1`, `fm`): the encoder mean and the decoded video
/// on the GPU — bf16 and f32, fused paths on, and f32 with them off — against f32 on the CPU,
/// and the GPU f32 rows against the official golden rows.
pub fn guard(dev: &Device, dir: &str) -> Result<Value> {
    let mut out = BTreeMap::new();
    for id in ["vae21", "vae22"] {
        println!("\n== VAE guard {id}: GPU vs f32 CPU (golden small config)");
        let g = Golden::open(format!("{dir}/{id}")).with_context(|| format!("golden {dir}/{id}"))?;
        let cfg = Config::from_golden_json(g.config()).map_err(|e| anyhow::anyhow!("{e}"))?;
        let load =
            |dtype, device: &Device| load_golden(g.dir(), &cfg, dtype, device).map_err(|e| anyhow::anyhow!("{e}"));
        let cpu = load(DType::F32, &Device::Cpu)?;
        let runs = [("bf16", DType::BF16, true), ("f32", DType::F32, true), ("f32 unfused", DType::F32, false)];
        let cases: Vec<String> =
            g.names().into_iter().filter_map(|n| n.strip_suffix(".x")).map(str::to_string).collect();
        for case in &cases {
            let x = g.tensor(&format!("{case}.x"))?;
            let z = g.tensor(&format!("{case}.dec.z"))?;
            let (mu_ref, out_ref) = (cpu.encode(x)?, cpu.decode(z)?);
            for (label, dtype, on) in runs {
                set_vae_kernels(on);
                let vae = load(dtype, dev)?;
                let mu = vae.encode(&x.to_device(dev)?.to_dtype(dtype)?)?;
                let video = vae.decode(&z.to_device(dev)?.to_dtype(dtype)?)?;
                set_vae_kernels(true);
                for (row, gpu, cpu) in [("encode z", &mu, &mu_ref), ("decode", &video, &out_ref)] {
                    let (e, m) = rel_err(gpu, cpu)?;
                    let key = format!("{id} {case} {row} {label}");
                    println!("  {key:<40} rel {e:.3e}  max|d|/max|ref| {m:.3e}");
                    out.insert(format!("{key}.rel"), e);
                    out.insert(format!("{key}.max_rel"), m);
                }
                // the resumable encode: the first 5 frames as a prefix, the rest resumed
                if x.dim(2)? > 5 {
                    set_vae_kernels(on);
                    let xd = x.to_device(dev)?.to_dtype(dtype)?;
                    let (_, state) = vae.encode_prefix(&xd.narrow(2, 0, 5)?)?;
                    let (rest, _) = vae.encode_resume(&state, &xd.narrow(2, 5, xd.dim(2)? - 5)?)?;
                    set_vae_kernels(true);
                    let whole = mu.narrow(2, 2, mu.dim(2)? - 2)?;
                    let (e, m) = rel_err(&rest, &whole)?;
                    let key = format!("{id} {case} resumed vs whole encode {label}");
                    println!("  {key:<40} rel {e:.3e}  max|d|/max|ref| {m:.3e}");
                    out.insert(format!("{key}.rel"), e);
                }
                if label == "f32" {
                    // `encode` gives the normalised latent `z`, `decode` the clamped video
                    for (row, gpu) in [("z", &mu), ("dec.out_clamped", &video)] {
                        let (e, m) = rel_err(gpu, g.tensor(&format!("{case}.{row}"))?)?;
                        let key = format!("{id} {case} {row} f32 vs golden");
                        println!("  {key:<40} rel {e:.3e}  max|d|/max|ref| {m:.3e}");
                        out.insert(format!("{key}.max_rel"), m);
                    }
                }
            }
        }
    }
    Ok(serde_json::to_value(out)?)
}

/// One table row: `f` timed (2 warm-ups) with the fused paths on for `reps` and off for
/// `baseline_reps` (0: not run), each with its median, min, all times and peak pool memory.
fn timed_row(
    dev: &Device,
    name: &str,
    shape: Value,
    (reps, baseline_reps): (usize, usize),
    mut f: impl FnMut() -> Result<()>,
) -> Result<Value> {
    let mut row = json!({ "name": name, "shape": shape });
    for (label, on, reps) in [("fused", true, reps), ("unfused", false, baseline_reps)] {
        if reps == 0 {
            continue;
        }
        set_vae_kernels(on);
        cuda::reset_peak_memory(dev)?;
        let r = gpu_ms(dev, 2, reps, &mut f);
        set_vae_kernels(true);
        let (median, all) = r?;
        row[label] = json!({ "gpu_ms": median, "gpu_ms_min": min(&all), "gpu_ms_all": all,
                             "peak_pool_bytes": cuda::memory(dev)?.peak_used_bytes });
    }
    println!(
        "  {name:<30} fused {:8.2} ms   candle composition {:8.2} ms",
        row["fused"]["gpu_ms"], row["unfused"]["gpu_ms"]
    );
    Ok(row)
}

/// One timed VAE call of the official baseline's table.
struct Case {
    name: &'static str,
    version: &'static str,
    encode: bool,
    shape: (usize, usize, usize, usize, usize),
}

const CASES: [Case; 8] = [
    Case { name: "wan21 encode 13f 224x224", version: "wan21", encode: true, shape: (1, 3, 13, 224, 224) },
    Case { name: "wan21 encode 1f 224x224", version: "wan21", encode: true, shape: (1, 3, 1, 224, 224) },
    Case { name: "wan21 decode 9 latents 28x28", version: "wan21", encode: false, shape: (1, 16, 9, 28, 28) },
    Case { name: "wan21 decode 2 latents 28x28", version: "wan21", encode: false, shape: (1, 16, 2, 28, 28) },
    Case { name: "wan22 encode 1f 224x448", version: "wan22", encode: true, shape: (1, 3, 1, 224, 448) },
    Case { name: "wan22 encode 1f 384x320", version: "wan22", encode: true, shape: (1, 3, 1, 384, 320) },
    Case { name: "wan22 decode 3 latents 14x28", version: "wan22", encode: false, shape: (1, 48, 3, 14, 28) },
    Case { name: "wan22 decode 3 latents 24x20", version: "wan22", encode: false, shape: (1, 48, 3, 24, 20) },
];

/// GPU ms (CUDA events; median and min after 2 warm-ups) of every [`CASES`] row with the fused
/// paths on (`reps`) and off (`baseline_reps`; 0 skips them), and each run's peak pool memory.
pub fn timing(dev: &Device, reps: usize, baseline_reps: usize) -> Result<Value> {
    println!("\n== VAE encode / decode at full size, bf16, seeded random weights: fused vs candle composition");
    let mut rows = Vec::new();
    for version in ["wan21", "wan22"] {
        let cfg = if version == "wan21" { Config::wan21() } else { Config::wan22() };
        let vae = WanVae::new(&cfg, device_vb(dev, 11)?)?;
        for case in CASES.iter().filter(|c| c.version == version) {
            let mut rng = SeededNoise::new(12);
            let input = rng.standard_normal(case.shape, dev)?.to_dtype(DType::BF16)?;
            let input = if case.encode { input.clamp(-1f32, 1f32)? } else { input };
            let call = |x: &Tensor| -> Result<()> {
                if case.encode {
                    vae.encode(x)?;
                } else {
                    vae.decode(x)?;
                }
                Ok(())
            };
            let row = timed_row(dev, case.name, json!(case.shape), (reps, baseline_reps), || call(&input))?;
            rows.push(row);
        }
        if version == "wan21" {
            rows.push(resumed_encode(dev, &vae, reps, baseline_reps)?);
        }
    }
    Ok(Value::Array(rows))
}

/// Cosmos's conditioning encode with the cached prefix: the causal state after the 5 constant
/// frames (blank frame, blank proprio slot) computed once, then each call encodes the 8 camera
/// frames (4 × wrist, 4 × primary) — the stateful encoder of the policy.
fn resumed_encode(dev: &Device, vae: &WanVae, reps: usize, baseline_reps: usize) -> Result<Value> {
    let mut rng = SeededNoise::new(12);
    let video = rng.standard_normal((1, 3, 13, 224, 224), dev)?.to_dtype(DType::BF16)?.clamp(-1f32, 1f32)?;
    let (prefix, rest) = (video.narrow(2, 0, 5)?.zeros_like()?, video.narrow(2, 5, 8)?);
    let (_, state) = vae.encode_prefix(&prefix)?;
    timed_row(
        dev,
        "wan21 encode 8f after a cached 5f prefix",
        json!([1, 3, 8, 224, 224]),
        (reps, baseline_reps),
        || Ok(vae.encode_resume(&state, &rest).map(|_| ())?),
    )
}
