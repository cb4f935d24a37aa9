//! GEMM shapes: the DiTs' bf16 GEMMs as the models run them and in alternative forms, and the
//! cuBLASLt plan chosen for every shape the linears have run.

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};

use crate::timing::gpu_ms;

/// GPU ms of one call of `f`: the median over 5 repetitions of 20 back-to-back calls.
fn per_call_ms(dev: &Device, mut f: impl FnMut() -> Result<Tensor>) -> Result<f64> {
    let (ms, _) = gpu_ms(dev, 1, 5, || {
        for _ in 0..20 {
            f()?;
        }
        Ok(())
    })?;
    Ok(ms / 20.0)
}

/// The table of `gemm` (the crate docs): per shape `(label, M, K, N)`, the variants' µs and
/// TFLOP/s (`2·M·K·N` per call; the padded and fused rows count the useful work only).
pub fn gemm(dev: &Device) -> Result<Vec<Value>> {
    use candle_core::Module;
    use wamachine_core::nn;
    println!("\n== bf16 GEMMs at the DiTs' shapes: x [M,K] times w [N,K]ᵀ (µs per call, TFLOP/s of the useful work)");
    let shapes: [(&str, usize, usize, usize); 9] = [
        ("fastwam video q/k/v/o", 294, 3072, 3072),
        ("fastwam video ffn up", 294, 3072, 14336),
        ("fastwam video ffn down", 294, 14336, 3072),
        ("fastwam action q/k/v/o", 32, 1024, 1024),
        ("motus video q/k/v/o", 360, 3072, 3072),
        ("motus video ffn up", 360, 3072, 14336),
        ("cosmos q/k/v/o", 1764, 2048, 2048),
        ("cosmos mlp up", 1764, 2048, 8192),
        ("cosmos mlp down", 1764, 8192, 2048),
    ];
    let rand = |dims: &[usize]| -> Result<Tensor> { Ok(Tensor::randn(0f32, 1f32, dims, dev)?.to_dtype(DType::BF16)?) };
    let mut rows = Vec::new();
    for (label, m, k, n) in shapes {
        let flop = 2.0 * (m * k * n) as f64;
        let x = rand(&[1, m, k])?;
        let w = rand(&[n, k])?;
        let x2 = x.squeeze(0)?;
        let mp = m.div_ceil(128) * 128;
        let xp = rand(&[mp, k])?;
        let bias = rand(&[n])?;
        let mut variants: Vec<(&str, f64)> = vec![
            (
                "linear 3-D (as the models)",
                per_call_ms(dev, || Ok(candle_nn::Linear::new(w.clone(), None).forward(&x)?))?,
            ),
            ("+ bias, lt_gemm (the models' path)", per_call_ms(dev, || Ok(nn::linear(&x, &w, Some(&bias))?))?),
            ("2-D x·wᵀ", per_call_ms(dev, || Ok(x2.matmul(&w.t()?)?))?),
            ("swapped w·xᵀ", per_call_ms(dev, || Ok(w.matmul(&x2.t()?)?))?),
            ("M padded to 128s", per_call_ms(dev, || Ok(xp.matmul(&w.t()?)?))?),
        ];
        if n == k {
            let (w3, b3) = (rand(&[3 * n, k])?, rand(&[3 * n])?);
            let fused = per_call_ms(dev, || Ok(x2.matmul(&w3.t()?)?))?;
            variants.push(("q/k/v fused (N = 3·D), per projection", fused / 3.0));
            let fused = per_call_ms(dev, || Ok(nn::linear(&x, &w3, Some(&b3))?))?;
            variants.push(("q/k/v fused + bias, lt_gemm, per projection", fused / 3.0));
        }
        let base = variants[0].1;
        println!("  {label} (M {m}, K {k}, N {n})");
        let mut row = json!({ "label": label, "m": m, "k": k, "n": n });
        for (name, ms) in &variants {
            println!(
                "    {name:<42} {:8.1} µs  {:6.0} TFLOP/s  {:5.2}x",
                ms * 1e3,
                flop / (ms * 1e-3) / 1e12,
                base / ms
            );
            row[*name] = json!({ "us": ms * 1e3, "tflops": flop / (ms * 1e-3) / 1e12 });
        }
        rows.push(row);
    }
    println!("\n  lt_gemm plans (cuBLASLt heuristic candidates, each timed; rank 0 = the heuristic's first)");
    println!(
        "    {:>5} {:>6} {:>6} {:>5} {:>10} {:>6} {:>10} {:>10}",
        "M", "N", "K", "gelu", "candidates", "rank", "chosen µs", "first µs"
    );
    for p in nn::lt_gemm::plans() {
        println!(
            "    {:>5} {:>6} {:>6} {:>5} {:>10} {:>6} {:>10.1} {:>10.1}",
            p.m, p.n, p.k, p.gelu, p.candidates, p.chosen, p.chosen_us, p.first_us
        );
        rows.push(json!({ "lt_plan": { "m": p.m, "n": p.n, "k": p.k, "gelu": p.gelu, "candidates": p.candidates,
            "chosen": p.chosen, "chosen_us": p.chosen_us, "first_us": p.first_us } }));
    }
    Ok(rows)
}
