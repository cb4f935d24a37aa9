//! Motus's / Fast-WAM's encoders on any device: the golden rows of umT5 (crate `wamachine-text`)
//! and Qwen3-VL, f32 and the bf16 speed path, then the latency of one full-size pass of each
//! with seeded random weights (bf16): umT5-XXL on 80 real tokens padded to Motus's 512, and
//! Qwen3-VL-2B on Motus's prompt shape — a 384×320 image (grid 1×24×20, 480 patches → 120 image
//! tokens) between 40 + 30 text tokens, L = 192.
//!
//! `cargo run --release -p wamachine-qwen3vl --example encoders_device [--features cuda] -- [DEVICE]`
//! (DEVICE `cpu` | `cuda` | `cuda:N`, default `cpu`; the full-size part, ≈ 17 GB of device
//! memory, is skipped on the CPU). Golden folders: `$WAMACHINE_GOLDEN/{umt5,qwen3vl}` if set,
//! else this checkout's `tests/golden`. Exit status 1 if an f32 golden row fails.

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::RandomBackend;
use wamachine_core::golden::{Golden, Report, Status, Tolerances, VerifyError};
use wamachine_qwen3vl::{Config, Grid, Inputs, Qwen3VL};
use wamachine_text::{TextEncoder, Tokens, Umt5Encoder};

type VerifyOn = fn(&Golden, &mut Report, DType, &Device) -> Result<(), VerifyError>;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let device = wamachine_core::device::parse(&std::env::args().nth(1).unwrap_or_else(|| "cpu".into()))?;
    println!("device: {}", wamachine_core::device::describe(&device));

    let checks: [(&str, &str, VerifyOn); 2] = [
        ("umt5", "wan_io.safetensors", wamachine_text::verify_on),
        ("qwen3vl", "io.safetensors", wamachine_qwen3vl::verify_on),
    ];
    let mut f32_failed = 0;
    for (name, io, verify_on) in checks {
        let golden = Golden::open_with(golden_dir(name), io)?;
        for dtype in [DType::F32, DType::BF16] {
            let mut report = Report::new(&golden, Tolerances::default());
            verify_on(&golden, &mut report, dtype, &device)?;
            println!("{name} golden, {dtype:?}:\n{report}");
            if dtype == DType::F32 {
                f32_failed += report.count(Status::Failed);
            }
        }
    }

    if device.is_cpu() {
        println!("full size skipped on the CPU");
    } else {
        let umt5 = timed_build("umt5-xxl", &device, |vb| Umt5Encoder::new(&wamachine_text::Config::umt5_xxl(), vb))?;
        let real = 80;
        let mut ids: Vec<u32> = (0..real - 1).map(|i| 2 + (i * 7919) % 250_000).collect();
        ids.push(1); // </s>
        ids.resize(512, 0);
        let tokens = Tokens::new(ids, real as usize);
        time("umt5-xxl encode, 80 real tokens → [1, 512, 4096]", &device, || {
            Ok(umt5.encode(&tokens)?.dims() == [1, 512, 4096])
        })?;
        drop(umt5);

        let cfg = Config::motus_vlm();
        let vlm = timed_build("qwen3-vl-2b", &device, |vb| Qwen3VL::new(&cfg, vb))?;
        let inputs = motus_prompt(&cfg, &device)?;
        let len = inputs.input_ids.dim(1)?;
        time(&format!("qwen3-vl-2b last hidden state, L = {len}, 480 patches"), &device, || {
            Ok(vlm.forward(&inputs)?.dims() == [1, len, 2048])
        })?;
    }
    if f32_failed > 0 {
        return Err(format!("{f32_failed} f32 golden rows failed on this device").into());
    }
    Ok(())
}

/// `$WAMACHINE_GOLDEN/<name>` (e.g. `tests/golden` of a copied checkout), else this checkout's.
fn golden_dir(name: &str) -> PathBuf {
    match std::env::var_os("WAMACHINE_GOLDEN") {
        Some(root) => PathBuf::from(root).join(name),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden").join(name),
    }
}

/// A full-size model with seeded random bf16 weights (drawn on the host, then uploaded).
fn timed_build<M>(
    name: &str,
    device: &Device,
    build: impl FnOnce(candle_nn::VarBuilder<'static>) -> candle_core::Result<M>,
) -> candle_core::Result<M> {
    let start = Instant::now();
    let model = build(RandomBackend::new(11).var_builder(DType::BF16, device))?;
    device.synchronize()?;
    println!("{name}: bf16 random weights built in {:.1} s", start.elapsed().as_secs_f64());
    Ok(model)
}

/// Mean / p50 / min wall time of `run` over 10 calls after 2 warm-up calls, synchronized.
fn time(what: &str, device: &Device, mut run: impl FnMut() -> candle_core::Result<bool>) -> candle_core::Result<()> {
    let mut ms = Vec::new();
    for rep in 0..12 {
        device.synchronize()?;
        let start = Instant::now();
        let shape_ok = run()?;
        device.synchronize()?;
        assert!(shape_ok, "{what}: unexpected output shape");
        if rep >= 2 {
            ms.push(start.elapsed().as_secs_f64() * 1e3);
        }
    }
    ms.sort_by(f64::total_cmp);
    let mean = ms.iter().sum::<f64>() / ms.len() as f64;
    println!("{what}, bf16: mean {mean:.2} ms, p50 {:.2} ms, min {:.2} ms (10 calls)", ms[ms.len() / 2], ms[0]);
    Ok(())
}

/// Motus's prompt shape: 40 text ids, `<|vision_start|>`, 120 image tokens, `<|vision_end|>`,
/// 30 text ids; pixel values a fixed pattern.
fn motus_prompt(cfg: &Config, device: &Device) -> candle_core::Result<Inputs> {
    let grid = Grid::new(1, 24, 20);
    let text = |n: u32, seed: u32| (0..n).map(move |i| 100 + (i * 7919 + seed) % 150_000);
    let mut ids: Vec<u32> = text(40, 1).collect();
    ids.push(cfg.vision_start_token_id);
    ids.extend(std::iter::repeat_n(cfg.image_token_id, grid.tokens(cfg.vision.spatial_merge_size)));
    ids.push(cfg.vision_end_token_id);
    ids.extend(text(30, 2));
    let len = ids.len();
    let features = cfg.vision.patch_features();
    let pixels: Vec<f32> = (0..grid.patches() * features).map(|i| (i as f32 * 0.37).sin()).collect();
    Ok(Inputs {
        input_ids: Tensor::from_vec(ids, (1, len), &Device::Cpu)?,
        attention_mask: None,
        pixel_values: Some(Tensor::from_vec(pixels, (grid.patches(), features), device)?),
        image_grid_thw: vec![grid],
    })
}
