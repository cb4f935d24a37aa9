//! O2A breakdown: the rest of the observation-to-action path per model at full size with seeded
//! random bf16 weights (VAE encode and decode, Motus's Qwen3-VL feature pass).

use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};
use wamachine_core::cuda;
use wamachine_solver::SeededNoise;

use crate::opts::Opts;
use crate::timing::{gpu_ms, median, weights_in_use};
use crate::weights::device_vb;

/// GPU ms (events, median of `reps` after 2 warm-ups) and host wall ms (with a synchronize,
/// median) of `f`.
fn timed(dev: &Device, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<Value> {
    let (gpu, all) = gpu_ms(dev, 2, reps, &mut f)?;
    let mut wall = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        dev.synchronize()?;
        wall.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(json!({ "gpu_ms": gpu, "gpu_ms_all": all, "wall_ms": median(&wall) }))
}

pub fn o2a(dev: &Device, model: &str, opts: &Opts) -> Result<Value> {
    use wamachine_vae::{Config as VaeConfig, WanVae};
    println!("\n== O2A breakdown {model}: full size, seeded random bf16 weights");
    let reps = opts.reps.clamp(3, 7);
    // (VAE config, encoded video [B, 3, T, H, W], decoded latent [B, z, T', h, w], what)
    let (cfg, enc, dec, what) = match model {
        "cosmos" => (
            VaeConfig::wan21(),
            (1, 3, 13, 224, 224),
            (1, 16, 9, 28, 28),
            "encode: the 13 pixel frames behind conditioning latent frames 0-3 (blank, proprio, wrist, \
             primary at 224x224); decode: the whole 9-frame latent (33 frames, official readout of the future images)",
        ),
        "fastwam" => (
            VaeConfig::wan22(),
            (1, 3, 1, 224, 448),
            (1, 48, 3, 14, 28),
            "encode: the current 224x448 frame; decode: the 3-frame video latent (9 frames, official IDM path)",
        ),
        "motus" => (
            VaeConfig::wan22(),
            (1, 3, 1, 384, 320),
            (1, 48, 3, 24, 20),
            "encode: the current 384x320 frame; decode: the 3-frame video latent (9 frames, official code)",
        ),
        other => bail!("unknown model {other}"),
    };
    println!("  {what}");
    let before = weights_in_use(dev)?;
    cuda::reset_peak_memory(dev)?;
    let vae = WanVae::new(&cfg, device_vb(dev, 11)?)?;
    let vae_bytes = weights_in_use(dev)? - before;
    let mut rng = SeededNoise::new(12);
    let video = rng.standard_normal(enc, dev)?.clamp(-1f32, 1f32)?;
    let latent = rng.standard_normal(dec, dev)?;
    let e = timed(dev, reps, || Ok(vae.encode(&video).map(|_| ())?))?;
    println!("  VAE encode {:?}: GPU {:.2} ms, wall {:.2} ms", enc, e["gpu_ms"], e["wall_ms"]);
    let d = timed(dev, reps, || Ok(vae.decode(&latent).map(|_| ())?))?;
    println!("  VAE decode {:?}: GPU {:.2} ms, wall {:.2} ms", dec, d["gpu_ms"], d["wall_ms"]);
    let peak = cuda::memory(dev)?.peak_used_bytes;
    drop(vae);
    let mut out = json!({
        "what": what,
        "vae": if model == "cosmos" { "wan21" } else { "wan22" },
        "vae_weights_bytes": vae_bytes,
        "vae_peak_pool_bytes": peak,
        "vae_encode": e, "vae_encode_shape": enc,
        "vae_decode": d, "vae_decode_shape": dec,
    });
    if model == "motus" {
        out["qwen3vl"] = qwen3vl_pass(dev, reps)?;
    }
    Ok(out)
}

/// One Qwen3-VL-2B feature pass (Motus's VLM, random bf16 weights): 190 tokens = 35 text +
/// vision start + 120 image tokens (a 384 × 320 frame: 24 × 20 patches of 16, merged 2 × 2)
/// + vision end + 33 text; pixel values [480, 1536].
fn qwen3vl_pass(dev: &Device, reps: usize) -> Result<Value> {
    use wamachine_qwen3vl::{Config, Grid, Inputs, Qwen3VL};
    let cfg = Config::motus_vlm();
    let before = weights_in_use(dev)?;
    cuda::reset_peak_memory(dev)?;
    let model = Qwen3VL::new(&cfg, device_vb(dev, 13)?)?;
    let bytes = weights_in_use(dev)? - before;
    let grid = Grid::new(1, 24, 20);
    let merged = 24 * 20 / (cfg.vision.spatial_merge_size * cfg.vision.spatial_merge_size);
    let mut ids: Vec<u32> = (0..35).map(|i| 1000 + 37 * i).collect();
    ids.push(cfg.vision_start_token_id);
    ids.extend(std::iter::repeat_n(cfg.image_token_id, merged));
    ids.push(cfg.vision_end_token_id);
    ids.extend((0..33).map(|i| 2000 + 41 * i));
    let len = ids.len();
    let mut rng = SeededNoise::new(14);
    let pixels = rng.standard_normal((24 * 20, cfg.vision.patch_features()), dev)?.to_dtype(DType::BF16)?;
    let inputs = Inputs {
        input_ids: Tensor::from_vec(ids, (1, len), dev)?,
        attention_mask: None,
        pixel_values: Some(pixels),
        image_grid_thw: vec![grid],
    };
    let r = timed(dev, reps, || Ok(model.forward(&inputs).map(|_| ())?))?;
    println!(
        "  Qwen3-VL-2B forward ({len} tokens, {merged} image tokens, 480 patches): GPU {:.2} ms, wall {:.2} ms",
        r["gpu_ms"], r["wall_ms"]
    );
    let peak = cuda::memory(dev)?.peak_used_bytes;
    Ok(json!({ "tokens": len, "image_tokens": merged, "weights_bytes": bytes, "peak_pool_bytes": peak, "forward": r }))
}
