//! GPU profile of the three World Action Models (issue 9, phase A).
//!
//! ```text
//! cargo build --release --features cuda --bench gpu_profile     # then pack and run on the GPU:
//! gpu_profile [kernels] [profile] [guard] [o2a] [gemm] [--models cosmos,fastwam,motus] [--reps N]
//!             [--baseline-reps N] [--golden DIR] [--json FILE]
//! ```
//! - `kernels`: every fused kernel against its CPU reference (the candle-op composition in f32
//!   on the same bf16-rounded random inputs), and its GPU time against the candle ops it replaces.
//! - `profile`: per model at full size with seeded random bf16 weights drawn on the GPU: one
//!   native replan timed with CUDA events (warm-up excluded, median of `--reps`), the same with
//!   every fused kernel off (candle baseline), per-forward device-bound times and the op
//!   breakdown (a spin kernel queued in front so the host enqueues the whole forward first),
//!   CUDA-graph replay of the block stack, peak GPU memory.
//! - `guard`: bf16 on the GPU vs f32 on the CPU on each small golden config.
//! - `o2a`: the rest of the observation-to-action path per model at full size with seeded random
//!   bf16 weights: VAE encode of the observation frames and VAE decode of what the official
//!   code decodes (Wan2.1 for Cosmos, Wan2.2 for Fast-WAM / Motus), and Motus's Qwen3-VL-2B
//!   feature pass (190 prompt tokens incl. 120 merged image tokens of a 384 × 320 frame);
//!   CUDA events (median of `--reps`, 2 warm-ups) and host wall time with a synchronize.
//!
//! - `gemm`: the bf16 GEMM shapes of the DiTs (small M: Fast-WAM's 294 video and 32 action tokens,
//!   Motus's 360 video tokens; Cosmos's 1764) as the models run them (`candle_nn::Linear` on a
//!   3-D input) and in the forms a fix could take: a 2-D call, the operands swapped
//!   (`w·xᵀ`), M padded to a multiple of 128, q/k/v fused into one `N = 3·D` GEMM.
//!
//! Without the `cuda` feature this bench only prints how to build it.

#[cfg(not(feature = "cuda"))]
fn main() {
    eprintln!("gpu_profile needs a CUDA build: cargo build --release --features cuda --bench gpu_profile");
}

#[cfg(feature = "cuda")]
fn main() -> anyhow::Result<()> {
    gpu::main()
}

#[cfg(feature = "cuda")]
mod gpu {
    use std::collections::BTreeMap;
    use std::sync::Arc;
    use std::time::Instant;

    use anyhow::{bail, Context, Result};
    use candle_core::{DType, Device, Shape, Tensor, D};
    use candle_nn::var_builder::SimpleBackend;
    use candle_nn::{Init, VarBuilder};
    use serde_json::{json, Value};
    use wamachine_core::cuda::{self, EventClock, GraphStep};
    use wamachine_core::graphs::{BlockGraphs, GraphInput};
    use wamachine_core::nn::fused::{self, Kernel};
    use wamachine_core::op_times::{self, OpTimes};
    use wamachine_core::{Hidden, SplitDit};
    use wamachine_solver::SeededNoise;

    // ------------------------------------------------------------------ options

    struct Opts {
        kernels: bool,
        profile: bool,
        guard: bool,
        o2a: bool,
        gemm: bool,
        models: Vec<String>,
        reps: usize,
        baseline_reps: usize,
        golden: String,
        json: Option<String>,
    }

    fn parse_args() -> Result<Opts> {
        let mut o = Opts {
            kernels: false,
            profile: false,
            guard: false,
            o2a: false,
            gemm: false,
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
            for m in opts.models.clone() {
                let r = match m.as_str() {
                    "cosmos" => profile_cosmos(&dev, &opts),
                    "fastwam" => profile_fastwam(&dev, &opts),
                    "motus" => profile_motus(&dev, &opts),
                    other => Err(anyhow::anyhow!("unknown model {other}")),
                };
                match r {
                    Ok(v) => {
                        summary.push(summary_line(&m, &v));
                        report["models"][m.as_str()] = v;
                    }
                    Err(e) => {
                        println!("PROFILE {m} FAILED: {e:#}");
                        report["models"][m.as_str()] = json!({ "error": format!("{e:#}") });
                        summary.push(format!("{m}: FAILED {e}"));
                    }
                }
                fused::set_all(true);
                save(&opts, &report)?;
            }
        }
        if opts.guard {
            for m in opts.models.clone() {
                let r = match m.as_str() {
                    "cosmos" => guard_cosmos(&dev, &opts.golden),
                    "fastwam" => guard_fastwam(&dev, &opts.golden),
                    "motus" => guard_motus(&dev, &opts.golden),
                    other => Err(anyhow::anyhow!("unknown model {other}")),
                };
                match r {
                    Ok(v) => {
                        summary.push(format!("guard {m}: {}", compact(&v)));
                        report["guard"][m.as_str()] = v;
                    }
                    Err(e) => {
                        println!("GUARD {m} FAILED: {e:#}");
                        report["guard"][m.as_str()] = json!({ "error": format!("{e:#}") });
                        summary.push(format!("guard {m}: FAILED {e}"));
                    }
                }
                save(&opts, &report)?;
            }
        }
        if opts.o2a {
            for m in opts.models.clone() {
                match o2a(&dev, &m, &opts) {
                    Ok(v) => {
                        summary.push(format!("o2a {m}: {}", compact(&v)));
                        report["o2a"][m.as_str()] = v;
                    }
                    Err(e) => {
                        println!("O2A {m} FAILED: {e:#}");
                        report["o2a"][m.as_str()] = json!({ "error": format!("{e:#}") });
                        summary.push(format!("o2a {m}: FAILED {e}"));
                    }
                }
                save(&opts, &report)?;
            }
        }
        println!("\n==== summary ({name})");
        for s in &summary {
            println!("{s}");
        }
        Ok(())
    }

    const GIB: f64 = (1u64 << 30) as f64;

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

    // ------------------------------------------------------------------ helpers

    fn median(v: &[f64]) -> f64 {
        let mut s = v.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        if s.is_empty() {
            f64::NAN
        } else {
            s[s.len() / 2]
        }
    }

    fn min(v: &[f64]) -> f64 {
        v.iter().cloned().fold(f64::INFINITY, f64::min)
    }

    /// GPU ms of one call of `f`: events around it, after `warm` untimed calls; median of `reps`.
    fn gpu_ms(dev: &Device, warm: usize, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, Vec<f64>)> {
        for _ in 0..warm {
            f()?;
        }
        dev.synchronize()?;
        let mut clock = EventClock::new(dev)?;
        let mut v = Vec::with_capacity(reps);
        for _ in 0..reps {
            clock.begin();
            f()?;
            clock.end();
            v.push(clock.try_take_ms()?);
        }
        Ok((median(&v), v))
    }

    /// (device-bound GPU ms, host enqueue ms, op breakdown) of one call of `f`, with a spin
    /// kernel of `spin_ms` queued in front.
    fn device_bound(dev: &Device, spin_ms: f64, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64, OpTimes)> {
        f()?;
        dev.synchronize()?;
        op_times::start(dev)?;
        cuda::spin(dev, spin_ms)?;
        let mut clock = EventClock::new(dev)?;
        let t0 = Instant::now();
        clock.begin();
        f()?;
        clock.end();
        let host = t0.elapsed().as_secs_f64() * 1e3;
        let ms = clock.try_take_ms()?;
        let ops = op_times::finish()?;
        Ok((ms, host, ops))
    }

    fn ops_json(ops: &OpTimes, total_ms: f64) -> Value {
        let mut m = serde_json::Map::new();
        for (op, (n, ms)) in &ops.per_op {
            m.insert(op.name().into(), json!({ "calls": n, "ms": ms }));
        }
        m.insert("other".into(), json!({ "ms": total_ms - ops.total_ms() }));
        Value::Object(m)
    }

    fn ops_line(ops: &OpTimes, total_ms: f64) -> String {
        let mut parts: Vec<String> =
            ops.per_op.iter().map(|(op, (n, ms))| format!("{} {ms:.2} ({n})", op.name())).collect();
        parts.push(format!("other {:.2}", total_ms - ops.total_ms()));
        parts.join(", ")
    }

    fn to_cpu_f64(t: &Tensor) -> Result<Tensor> {
        Ok(t.to_device(&Device::Cpu)?.to_dtype(DType::F64)?)
    }

    /// (‖a − b‖/‖b‖, max|a − b|/max|b|); NaN if `a` is not finite.
    fn rel_err(a: &Tensor, b: &Tensor) -> Result<(f64, f64)> {
        let (a, b) = (to_cpu_f64(a)?, to_cpu_f64(b)?);
        if a.dims() != b.dims() {
            bail!("shape {:?} vs {:?}", a.dims(), b.dims());
        }
        let d = (&a - &b)?;
        let finite = a.flatten_all()?.to_vec1::<f64>()?.iter().all(|v| v.is_finite());
        if !finite {
            return Ok((f64::NAN, f64::NAN));
        }
        let n = d.sqr()?.sum_all()?.to_scalar::<f64>()?.sqrt();
        let r = b.sqr()?.sum_all()?.to_scalar::<f64>()?.sqrt();
        let dm = d.abs()?.max_all()?.to_scalar::<f64>()?;
        let bm = b.abs()?.max_all()?.to_scalar::<f64>()?;
        Ok((n / r.max(1e-30), dm / bm.max(1e-30)))
    }

    /// Seeded N(0, 1) `shape` rounded to `dtype`, returned on the GPU and as f32 on the CPU.
    fn pair(rng: &mut SeededNoise, shape: impl Into<Shape>, dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
        let t = rng.standard_normal(shape, &Device::Cpu)?.to_dtype(dtype)?;
        Ok((t.to_device(dev)?, t.to_dtype(DType::F32)?))
    }

    // ------------------------------------------------------------------ random weights on the GPU

    /// [`wamachine_core::checkpoint::RandomBackend`]'s scale rule (rank ≥ 2: `z/√fan_in`; bias:
    /// `0.02·z`; other rank ≤ 1: `1 + 0.1·z`), drawn by cuRAND on the GPU in construction order
    /// from the device seed: gigabytes of weights in milliseconds, no host traffic.
    struct DeviceRandom;

    impl SimpleBackend for DeviceRandom {
        fn get(&self, shape: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
            if dtype.is_int() {
                return Tensor::zeros(shape, dtype, dev);
            }
            let dims = shape.dims();
            let n = shape.elem_count();
            let (scale, shift) = if dims.len() >= 2 {
                (1.0 / ((n / dims[0].max(1)).max(1) as f64).sqrt(), 0.0)
            } else if name.ends_with("bias") {
                (0.02, 0.0)
            } else {
                (0.1, 1.0)
            };
            Tensor::randn(0f32, 1f32, shape, dev)?.affine(scale, shift)?.to_dtype(dtype)
        }

        fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
            candle_core::bail!("DeviceRandom needs a shape for `{name}`")
        }

        fn contains_tensor(&self, _: &str) -> bool {
            true
        }
    }

    fn device_vb(dev: &Device, seed: u64) -> Result<VarBuilder<'static>> {
        dev.set_seed(seed)?;
        Ok(VarBuilder::from_backend(Box::new(DeviceRandom), DType::BF16, dev.clone()))
    }

    // ------------------------------------------------------------------ kernel checks

    struct Case {
        name: String,
        tol: f64,
        /// GPU result with the fused kernels on.
        gpu: Box<dyn Fn() -> candle_core::Result<Tensor>>,
        /// The same call on the CPU in f32 (reference).
        cpu: Box<dyn Fn() -> candle_core::Result<Tensor>>,
        /// Kernel families the case exercises (disabled for the candle-ops timing).
        kernels: Vec<Kernel>,
    }

    /// `f` with the cuBLASLt linear off: the GEMM + bias-kernel path it replaces.
    fn without_lt(f: impl FnOnce() -> candle_core::Result<Tensor>) -> candle_core::Result<Tensor> {
        let on = fused::is_enabled(Kernel::LtGemm);
        fused::set_enabled(Kernel::LtGemm, false);
        let r = f();
        fused::set_enabled(Kernel::LtGemm, on);
        r
    }

    fn kernels(dev: &Device) -> Result<(Vec<Value>, Vec<Kernel>)> {
        use candle_core::Module;
        use wamachine_core::nn::{self as nn, RopeAxis, RopeFreqs, RopePairing, RopeTable};
        println!(
            "\n== fused kernels: GPU vs CPU f32 reference (same bf16-rounded inputs), GPU time fused vs candle ops"
        );
        let mut rng = SeededNoise::new(2024);
        let mut cases: Vec<Case> = Vec::new();
        let bf = DType::BF16;

        // attention at the model shapes (+ masks, odd sizes, a strided q)
        // (the grids of the action and "split" shapes are small: keys split over blocks; those of
        // the Cosmos shapes fill the GPU with 128-row blocks)
        let attn_shapes: [(&str, usize, usize, usize, usize, usize, bool); 13] = [
            ("cosmos self 1764", 1, 16, 1764, 1764, 128, false),
            ("cosmos cross 1764x512", 1, 16, 1764, 512, 128, false),
            ("fastwam video 294 ffc-mask", 1, 24, 294, 294, 128, true),
            ("fastwam video cross 294x129", 1, 24, 294, 129, 128, false),
            ("fastwam action 32x326", 1, 24, 32, 326, 128, false),
            ("fastwam action cross 32x129", 1, 24, 32, 129, 128, false),
            ("split masked 40x300 d64", 1, 2, 40, 300, 64, true),
            ("split b2 h3 20x200 d32 mask", 2, 3, 20, 200, 32, true),
            // grids that fill the GPU but run 64-row blocks (masked, D < 128: 128-row blocks
            // measured 1.7x slower there)
            ("full grid masked 300x200 d64", 1, 48, 300, 200, 64, true),
            ("full grid b2 d32 mask 257x130", 2, 24, 257, 130, 32, true),
            ("motus joint 571", 1, 24, 571, 571, 128, false),
            ("golden-like b2 h4 48 d32 mask", 2, 4, 48, 48, 32, true),
            ("odd 77x50 d64 mask", 1, 3, 77, 50, 64, true),
        ];
        for (label, b, h, nq, nk, d, masked) in attn_shapes {
            let (qg, qc) = pair(&mut rng, (b, h, nq, d), bf, dev)?;
            let (kg, kc) = pair(&mut rng, (b, h, nk, d), bf, dev)?;
            let (vg, vc) = pair(&mut rng, (b, h, nk, d), bf, dev)?;
            let mask_c = if masked {
                // first-frame-causal style plus a few random −∞ (never a whole row)
                let per = (nq / 3).max(1);
                let m = nn::attention::additive_mask(nq, nk, &Device::Cpu, |i, j| {
                    (i >= per || j < per.min(nk)) && (j == 0 || (i * 31 + j * 17) % 11 != 0)
                })?;
                Some(m)
            } else {
                None
            };
            let mask_g = mask_c.as_ref().map(|m| m.to_device(dev)).transpose()?;
            let scale = 1.0 / (d as f64).sqrt();
            let (qg2, kg2, vg2, mg2) = (qg.clone(), kg.clone(), vg.clone(), mask_g.clone());
            let (qc2, kc2, vc2, mc2) = (qc.clone(), kc.clone(), vc.clone(), mask_c.clone());
            let split = label.contains("action") || label.starts_with("split");
            let wide = label.starts_with("cosmos");
            let mut families = vec![Kernel::FlashAttention, Kernel::Softmax];
            families.extend(split.then_some(Kernel::SplitKeys));
            families.extend(wide.then_some(Kernel::FlashWide));
            cases.push(Case {
                name: format!("attention {label} [{b},{h},{nq},{nk},{d}]"),
                tol: 1.5e-2,
                gpu: Box::new(move || nn::attention(&qg2, &kg2, &vg2, mg2.as_ref(), scale)),
                cpu: Box::new(move || nn::attention(&qc2, &kc2, &vc2, mc2.as_ref(), scale)),
                kernels: families,
            });
            // the same call with one kernel family off: a same-call A/B
            let mut without = |off: Kernel, name: String, kernels: Vec<Kernel>| {
                let (qg2, kg2, vg2, mg2) = (qg.clone(), kg.clone(), vg.clone(), mask_g.clone());
                let (qc2, kc2, vc2, mc2) = (qc.clone(), kc.clone(), vc.clone(), mask_c.clone());
                cases.push(Case {
                    name,
                    tol: 1.5e-2,
                    gpu: Box::new(move || {
                        fused::set_enabled(off, false);
                        let r = nn::attention(&qg2, &kg2, &vg2, mg2.as_ref(), scale);
                        fused::set_enabled(off, true);
                        r
                    }),
                    cpu: Box::new(move || nn::attention(&qc2, &kc2, &vc2, mc2.as_ref(), scale)),
                    kernels,
                });
            };
            if wide {
                without(
                    Kernel::FlashWide,
                    format!("64-row blocks {label}"),
                    vec![Kernel::FlashAttention, Kernel::Softmax],
                );
            }
            if split {
                // one block per query block and head
                without(
                    Kernel::SplitKeys,
                    format!("unsplit keys {label}"),
                    vec![Kernel::FlashAttention, Kernel::Softmax],
                );
            }
            if masked || label.starts_with("fastwam action") {
                // the unfused fallback: cuBLAS logits + fused softmax
                without(Kernel::FlashAttention, format!("softmax path {label}"), vec![Kernel::Softmax]);
            }
        }
        // strided q: [B, N, H, d] viewed as [B, H, N, d]
        {
            let (qg, qc) = pair(&mut rng, (1, 200, 8, 128), bf, dev)?;
            let (kg, kc) = pair(&mut rng, (1, 8, 130, 128), bf, dev)?;
            let (vg, vc) = pair(&mut rng, (1, 8, 130, 128), bf, dev)?;
            let s = 1.0 / 128f64.sqrt();
            let (qg2, kg2, vg2, qc2, kc2, vc2) =
                (qg.clone(), kg.clone(), vg.clone(), qc.clone(), kc.clone(), vc.clone());
            cases.push(Case {
                name: "attention strided q [1,8,200,130,128]".into(),
                tol: 1.5e-2,
                gpu: Box::new(move || nn::attention(&qg.transpose(1, 2)?, &kg, &vg, None, s)),
                cpu: Box::new(move || nn::attention(&qc.transpose(1, 2)?, &kc, &vc, None, s)),
                kernels: vec![Kernel::FlashAttention],
            });
            // the unfused path on strided head views (split_heads_lazy / norm_rope_heads results)
            let kview = |k: &Tensor| k.transpose(1, 2).and_then(|t| t.contiguous()).and_then(|t| t.transpose(1, 2));
            cases.push(Case {
                name: "softmax path strided q/k/v views".into(),
                tol: 1.5e-2,
                gpu: Box::new(move || {
                    fused::set_enabled(Kernel::FlashAttention, false);
                    let r = nn::attention(&qg2.transpose(1, 2)?, &kview(&kg2)?, &kview(&vg2)?, None, s);
                    fused::set_enabled(Kernel::FlashAttention, true);
                    r
                }),
                cpu: Box::new(move || nn::attention(&qc2.transpose(1, 2)?, &kc2, &vc2, None, s)),
                kernels: vec![Kernel::Softmax],
            });
        }

        // joint attention over segments read in place vs attention over their concatenation:
        // Fast-WAM's action step ([video prefill ; own] keys, own keys a strided head view) and
        // Motus's three experts ([video ; action ; und] for q, k and v)
        {
            let seg = |rng: &mut SeededNoise, n: usize| pair(rng, (1, 24, n, 128), bf, dev);
            let (qg, qc) = seg(&mut rng, 32)?;
            let (kpg, kpc) = seg(&mut rng, 294)?;
            let (vpg, vpc) = seg(&mut rng, 294)?;
            let (kog, koc) = pair(&mut rng, (1, 32, 24, 128), bf, dev)?;
            let (vog, voc) = seg(&mut rng, 32)?;
            let s = 1.0 / 128f64.sqrt();
            cases.push(Case {
                name: "joint attention fastwam action [294 ; 32 strided]".into(),
                tol: 1.5e-2,
                gpu: Box::new(move || {
                    nn::joint_attention(&[&qg], &[&kpg, &kog.transpose(1, 2)?], &[&vpg, &vog], None, s)
                }),
                cpu: Box::new(move || {
                    let k = Tensor::cat(&[&kpc, &koc.transpose(1, 2)?], 2)?;
                    nn::attention(&qc, &k, &Tensor::cat(&[&vpc, &voc], 2)?, None, s)
                }),
                kernels: vec![Kernel::FlashAttention, Kernel::SplitKeys],
            });
            let three = |rng: &mut SeededNoise| -> Result<(Vec<Tensor>, Vec<Tensor>)> {
                let (mut g, mut c) = (Vec::new(), Vec::new());
                for n in [490, 49, 32] {
                    let (a, b) = seg(rng, n)?;
                    g.push(a);
                    c.push(b);
                }
                Ok((g, c))
            };
            let ((qg, qc), (kg, kc), (vg, vc)) = (three(&mut rng)?, three(&mut rng)?, three(&mut rng)?);
            fn refs(ts: &[Tensor]) -> Vec<&Tensor> {
                ts.iter().collect()
            }
            cases.push(Case {
                name: "joint attention motus [490 ; 49 ; 32]".into(),
                tol: 1.5e-2,
                gpu: Box::new(move || nn::joint_attention(&refs(&qg), &refs(&kg), &refs(&vg), None, s)),
                cpu: Box::new(move || {
                    let cat = |ts: &[Tensor]| Tensor::cat(ts, 2);
                    nn::attention(&cat(&qc)?, &cat(&kc)?, &cat(&vc)?, None, s)
                }),
                kernels: vec![Kernel::FlashAttention],
            });
        }

        // LayerNorm (+ modulation), Cosmos layout (bf16, per-frame rows) and Fast-WAM layout (f32)
        {
            let (xg, xc) = pair(&mut rng, (1, 9, 14, 14, 2048), bf, dev)?;
            let (mg, mc) = pair(&mut rng, (1, 9, 3 * 2048), bf, dev)?;
            let chunks = |m: &Tensor| -> candle_core::Result<Vec<Tensor>> {
                m.chunk(3, D::Minus1)?.into_iter().map(|c| c.unsqueeze(2)?.unsqueeze(2)).collect()
            };
            let (cg, cc) = (chunks(&mg)?, chunks(&mc)?);
            let (xg1, xc1) = (xg.clone(), xc.clone());
            cases.push(Case {
                name: "layer_norm bf16 [1,9,14,14,2048]".into(),
                tol: 1e-2,
                gpu: Box::new(move || nn::layer_norm(&xg1, 1e-6)),
                cpu: Box::new(move || nn::layer_norm(&xc1, 1e-6)),
                kernels: vec![Kernel::LayerNorm],
            });
            let (xg1, xc1, cg1, cc1) = (xg.clone(), xc.clone(), cg.clone(), cc.clone());
            cases.push(Case {
                name: "layer_norm+modulate bf16 cosmos per-frame".into(),
                tol: 1e-2,
                gpu: Box::new(move || nn::layer_norm_modulate(&xg1, &cg1[0], &cg1[1], 1e-6)),
                cpu: Box::new(move || nn::layer_norm_modulate(&xc1, &cc1[0], &cc1[1], 1e-6)),
                kernels: vec![Kernel::LayerNorm, Kernel::Modulate],
            });
            let (xg1, xc1, cg1, cc1) = (xg.clone(), xc.clone(), cg.clone(), cc.clone());
            cases.push(Case {
                name: "modulate bf16 cosmos per-frame".into(),
                tol: 1e-2,
                gpu: Box::new(move || nn::modulate(&xg1, &cg1[0], &cg1[1])),
                cpu: Box::new(move || nn::modulate(&xc1, &cc1[0], &cc1[1])),
                kernels: vec![Kernel::Modulate],
            });
            let (yg, yc) = pair(&mut rng, (1, 9, 14, 14, 2048), bf, dev)?;
            let (xg1, xc1, cg1, cc1) = (xg.clone(), xc.clone(), cg.clone(), cc.clone());
            cases.push(Case {
                name: "gated_add bf16 cosmos per-frame".into(),
                tol: 1e-2,
                gpu: Box::new(move || nn::gated_add(&xg1, &cg1[2], &yg)),
                cpu: Box::new(move || nn::gated_add(&xc1, &cc1[2], &yc)),
                kernels: vec![Kernel::GatedAdd],
            });
        }
        {
            let f = DType::F32;
            let (hg, hc) = pair(&mut rng, (1, 3, 98, 3072), f, dev)?;
            let (tg, tc) = pair(&mut rng, (3, 6, 3072), f, dev)?;
            let rows = |t: &Tensor, i: usize| t.narrow(1, i, 1).and_then(|c| c.unsqueeze(0));
            let (s_g, c_g, g_g) = (rows(&tg, 3)?, rows(&tg, 4)?, rows(&tg, 5)?);
            let (s_c, c_c, g_c) = (rows(&tc, 3)?, rows(&tc, 4)?, rows(&tc, 5)?);
            let (hg1, hc1) = (hg.clone(), hc.clone());
            cases.push(Case {
                name: "layer_norm+modulate f32 fastwam per-frame [1,3,98,3072]".into(),
                tol: 1e-5,
                gpu: Box::new(move || nn::layer_norm_modulate(&hg1, &s_g, &c_g, 1e-6)),
                cpu: Box::new(move || nn::layer_norm_modulate(&hc1, &s_c, &c_c, 1e-6)),
                kernels: vec![Kernel::LayerNorm, Kernel::Modulate],
            });
            let (yg, yc) = pair(&mut rng, (1, 3, 98, 3072), f, dev)?;
            let (hg1, hc1) = (hg.clone(), hc.clone());
            cases.push(Case {
                name: "gated_add f32 fastwam per-frame".into(),
                tol: 1e-6,
                gpu: Box::new(move || nn::gated_add(&hg1, &g_g, &yg)),
                cpu: Box::new(move || nn::gated_add(&hc1, &g_c, &yc)),
                kernels: vec![Kernel::GatedAdd],
            });
            // affine LayerNorm (norm3)
            let (wg, wc) = pair(&mut rng, 3072, f, dev)?;
            let (bg, bc) = pair(&mut rng, 3072, f, dev)?;
            let mk = |w: &Tensor, b: &Tensor, d: &Device| {
                let map = std::collections::HashMap::from([
                    ("weight".to_string(), w.clone()),
                    ("bias".to_string(), b.clone()),
                ]);
                nn::LayerNorm::new(3072, 1e-6, VarBuilder::from_tensors(map, DType::F32, d))
            };
            let (lg, lc) = (mk(&wg, &bg, dev)?, mk(&wc, &bc, &Device::Cpu)?);
            let (hg1, hc1) = (hg.reshape((1, 294, 3072))?, hc.reshape((1, 294, 3072))?);
            cases.push(Case {
                name: "layer_norm affine f32 [1,294,3072]".into(),
                tol: 1e-5,
                gpu: Box::new(move || candle_core::Module::forward(&lg, &hg1)),
                cpu: Box::new(move || candle_core::Module::forward(&lc, &hc1)),
                kernels: vec![Kernel::LayerNorm],
            });
        }
        // RMSNorm: per-head rows of 128 (warp path), full-width 3072 (block path)
        {
            let (xg, xc) = pair(&mut rng, (1, 16, 1764, 128), bf, dev)?;
            let (wg, wc) = pair(&mut rng, 128, DType::F32, dev)?;
            let (ng, nc) = (
                nn::RmsNorm::from_weight(wg.affine(0.1, 1.0)?, 1e-6),
                nn::RmsNorm::from_weight(wc.affine(0.1, 1.0)?, 1e-6),
            );
            cases.push(Case {
                name: "rms_norm bf16 per-head [1,16,1764,128] (f32 w)".into(),
                tol: 1e-2,
                gpu: Box::new(move || candle_core::Module::forward(&ng, &xg)),
                cpu: Box::new(move || candle_core::Module::forward(&nc, &xc)),
                kernels: vec![Kernel::RmsNorm],
            });
            let (xg, xc) = pair(&mut rng, (1, 294, 3072), bf, dev)?;
            let (wg, wc) = pair(&mut rng, 3072, bf, dev)?;
            let (ng, nc) = (nn::RmsNorm::from_weight(wg, 1e-6), nn::RmsNorm::from_weight(wc, 1e-6));
            cases.push(Case {
                name: "rms_norm bf16 full-width [1,294,3072] (bf16 w)".into(),
                tol: 1e-2,
                gpu: Box::new(move || candle_core::Module::forward(&ng, &xg)),
                cpu: Box::new(move || candle_core::Module::forward(&nc, &xc)),
                kernels: vec![Kernel::RmsNorm],
            });
        }
        // linear + bias (+ GELU-tanh)
        {
            let (xg, xc) = pair(&mut rng, (1, 294, 3072), bf, dev)?;
            let (wg, wc) = pair(&mut rng, (14336, 3072), bf, dev)?;
            let (wg, wc) = (
                wg.affine(1.0 / 3072f64.sqrt(), 0.0)?,
                wc.affine(1.0 / 3072f64.sqrt(), 0.0)?.to_dtype(bf)?.to_dtype(DType::F32)?,
            );
            let (bg, bc) = pair(&mut rng, 14336, bf, dev)?;
            let (xg1, xc1, wg1, wc1, bg1, bc1) =
                (xg.clone(), xc.clone(), wg.clone(), wc.clone(), bg.clone(), bc.clone());
            cases.push(Case {
                name: "linear+bias bf16 [294,3072]x[14336]".into(),
                tol: 1.5e-2,
                gpu: Box::new(move || without_lt(|| nn::linear(&xg1, &wg1, Some(&bg1)))),
                cpu: Box::new(move || nn::linear(&xc1, &wc1, Some(&bc1))),
                kernels: vec![Kernel::BiasAct],
            });
            cases.push(Case {
                name: "linear+bias+gelu_tanh bf16 [294,3072]x[14336]".into(),
                tol: 1.5e-2,
                gpu: Box::new(move || {
                    without_lt(|| nn::linear_act(&xg, &wg, Some(&bg), Some(nn::Activation::GeluTanh)))
                }),
                cpu: Box::new(move || nn::linear_act(&xc, &wc, Some(&bc), Some(nn::Activation::GeluTanh))),
                kernels: vec![Kernel::BiasAct],
            });
        }
        // the flat elementwise kernels: GELU-erf without bias (Cosmos MLP), the ungated f32 + bf16
        // residual (Wan cross-attention)
        {
            let (xg, xc) = pair(&mut rng, (1764, 8192), bf, dev)?;
            cases.push(Case {
                name: "act gelu_erf bf16 [1764,8192]".into(),
                tol: 1e-2,
                gpu: Box::new(move || nn::Activation::GeluErf.forward(&xg)),
                cpu: Box::new(move || nn::Activation::GeluErf.forward(&xc)),
                kernels: vec![Kernel::BiasAct],
            });
            let (hg, hc) = pair(&mut rng, (1, 294, 3072), DType::F32, dev)?;
            let (yg, yc) = pair(&mut rng, (1, 294, 3072), bf, dev)?;
            cases.push(Case {
                name: "residual add f32 + bf16 [294,3072]".into(),
                tol: 1e-5,
                gpu: Box::new(move || nn::residual_add(&hg, &yg)),
                cpu: Box::new(move || nn::residual_add(&hc, &yc)),
                kernels: vec![Kernel::GatedAdd],
            });
        }
        // cuBLASLt (bias / GELU-tanh epilogue, timed candidates) against GEMM + bias kernel, at
        // the DiTs' linear shapes: "candle ms" here is the GEMM + fused bias path
        for (m, k, n, gelu) in [
            (294usize, 3072usize, 3072usize, false),
            (294, 3072, 14336, true),
            (294, 14336, 3072, false),
            (32, 1024, 1024, false),
            (360, 3072, 3072, false),
            (1764, 2048, 2048, false),
            (1764, 2048, 8192, true),
        ] {
            let (xg, xc) = pair(&mut rng, (1, m, k), bf, dev)?;
            let (wg, wc) = pair(&mut rng, (n, k), bf, dev)?;
            let s = 1.0 / (k as f64).sqrt();
            let (wg, wc) = (wg.affine(s, 0.0)?, wc.affine(s, 0.0)?.to_dtype(bf)?.to_dtype(DType::F32)?);
            let (bg, bc) = pair(&mut rng, n, bf, dev)?;
            let act = gelu.then_some(nn::Activation::GeluTanh);
            cases.push(Case {
                name: format!("lt_gemm {}[{m},{k}]x[{n}]", if gelu { "gelu " } else { "" }),
                tol: 1.5e-2,
                gpu: Box::new(move || nn::linear_act(&xg, &wg, Some(&bg), act)),
                cpu: Box::new(move || nn::linear_act(&xc, &wc, Some(&bc), act)),
                kernels: vec![Kernel::LtGemm],
            });
        }
        // RoPE: Wan interleaved (3-D grid 3×7×14) and Cosmos halves (9×14×14)
        {
            let axes = |d: usize| {
                let h = d / 2;
                [
                    RopeAxis { pairs: h - 2 * (h / 3), theta: 10000.0 },
                    RopeAxis { pairs: h / 3, theta: 10000.0 },
                    RopeAxis { pairs: h / 3, theta: 10000.0 },
                ]
            };
            for (label, grid, pairing, heads) in [
                ("interleaved fastwam", (3usize, 7usize, 14usize), RopePairing::Interleaved, 24usize),
                ("halves cosmos", (9, 14, 14), RopePairing::Halves, 16),
            ] {
                let n = grid.0 * grid.1 * grid.2;
                let tg = RopeTable::grid_3d(axes(128), grid, RopeFreqs::F64, pairing, dev)?;
                let tc = RopeTable::grid_3d(axes(128), grid, RopeFreqs::F64, pairing, &Device::Cpu)?;
                let (xg, xc) = pair(&mut rng, (1, heads, n, 128), bf, dev)?;
                cases.push(Case {
                    name: format!("rope f32-math {label} [1,{heads},{n},128]"),
                    tol: 1e-2,
                    gpu: Box::new(move || tg.apply_f32(&xg)),
                    cpu: Box::new(move || tc.apply_f32(&xc)),
                    kernels: vec![Kernel::Rope],
                });
            }
        }

        // fused q/k path: RMS (per head / across heads) + RoPE into a strided head view
        {
            let axes = |d: usize| {
                let h = d / 2;
                [
                    RopeAxis { pairs: h - 2 * (h / 3), theta: 10000.0 },
                    RopeAxis { pairs: h / 3, theta: 10000.0 },
                    RopeAxis { pairs: h / 3, theta: 10000.0 },
                ]
            };
            for (label, grid, pairing, heads, per_head, wdt, with_rope) in [
                (
                    "cosmos per-head halves",
                    (9usize, 14usize, 14usize),
                    RopePairing::Halves,
                    16usize,
                    true,
                    DType::F32,
                    true,
                ),
                ("wan full-width interleaved", (3, 7, 14), RopePairing::Interleaved, 24, false, DType::BF16, true),
                ("wan full-width, no rope", (3, 7, 14), RopePairing::Interleaved, 24, false, DType::BF16, false),
                ("cosmos per-head, no rope", (9, 14, 14), RopePairing::Halves, 16, true, DType::F32, false),
            ] {
                let n = grid.0 * grid.1 * grid.2;
                let tg = RopeTable::grid_3d(axes(128), grid, RopeFreqs::F64, pairing, dev)?;
                let tc = RopeTable::grid_3d(axes(128), grid, RopeFreqs::F64, pairing, &Device::Cpu)?;
                let (xg, xc) = pair(&mut rng, (1, n, heads * 128), bf, dev)?;
                let wl = if per_head { 128 } else { heads * 128 };
                let (wg, wc) = pair(&mut rng, wl, wdt, dev)?;
                let (ng, nc) = (nn::RmsNorm::from_weight(wg, 1e-6), nn::RmsNorm::from_weight(wc.to_dtype(wdt)?, 1e-6));
                cases.push(Case {
                    name: format!("norm_rope_heads {label} [1,{n},{heads}x128]"),
                    tol: 1e-2,
                    gpu: Box::new(move || nn::norm_rope_heads(&xg, heads, &ng, with_rope.then_some(&tg))),
                    cpu: Box::new(move || nn::norm_rope_heads(&xc, heads, &nc, with_rope.then_some(&tc))),
                    kernels: if with_rope { vec![Kernel::RmsNorm, Kernel::Rope] } else { vec![Kernel::RmsNorm] },
                });
            }
            // the k block of a fused q/k/v output, read in place (rows 3·H·d apart), batch 2
            let grid = (3, 7, 14);
            let n = grid.0 * grid.1 * grid.2;
            let tg = RopeTable::grid_3d(axes(128), grid, RopeFreqs::F64, RopePairing::Interleaved, dev)?;
            let tc = RopeTable::grid_3d(axes(128), grid, RopeFreqs::F64, RopePairing::Interleaved, &Device::Cpu)?;
            let (xg, xc) = pair(&mut rng, (2, n, 3 * 24 * 128), bf, dev)?;
            let (wg, wc) = pair(&mut rng, 24 * 128, bf, dev)?;
            let (ng, nc) = (nn::RmsNorm::from_weight(wg, 1e-6), nn::RmsNorm::from_weight(wc.to_dtype(bf)?, 1e-6));
            cases.push(Case {
                name: format!("norm_rope_heads wan fused q/k/v k block [2,{n},3x24x128]"),
                tol: 1e-2,
                gpu: Box::new(move || nn::norm_rope_heads(&nn::split_qkv(&xg, 24)?.1, 24, &ng, Some(&tg))),
                cpu: Box::new(move || nn::norm_rope_heads(&nn::split_qkv(&xc, 24)?.1, 24, &nc, Some(&tc))),
                kernels: vec![Kernel::RmsNorm, Kernel::Rope],
            });
        }

        let mut rows = Vec::new();
        let mut failed: Vec<Kernel> = Vec::new();
        println!(
            "{:<56} {:>10} {:>10} {:>10} {:>10} {:>7}",
            "case", "rel_err", "max_rel", "fused ms", "candle ms", "x"
        );
        for c in &cases {
            let res = (|| -> Result<Value> {
                fused::set_all(true);
                let g = (c.gpu)()?;
                let r = (c.cpu)()?;
                let (e, emax) = rel_err(&g, &r)?;
                // repeatability: a second launch must give the same bits
                let g2 = (c.gpu)()?;
                let (rep, _) = rel_err(&g2, &g)?;
                let (fused_ms, _) = gpu_ms(dev, 2, 15, || Ok((c.gpu)().map(|_| ())?))?;
                for k in &c.kernels {
                    fused::set_enabled(*k, false);
                }
                let candle = gpu_ms(dev, 2, 15, || Ok((c.gpu)().map(|_| ())?)).map(|v| v.0).unwrap_or(f64::NAN);
                fused::set_all(true);
                let ok = e.is_finite() && e < c.tol && rep == 0.0;
                println!(
                    "{:<56} {:>10.3e} {:>10.3e} {:>10.4} {:>10.4} {:>7.1} {}",
                    c.name,
                    e,
                    emax,
                    fused_ms,
                    candle,
                    candle / fused_ms,
                    if ok { "ok" } else { "FAIL" }
                );
                Ok(json!({ "case": c.name, "rel_err": e, "max_rel": emax, "repeat_diff": rep, "tol": c.tol,
                           "fused_ms": fused_ms, "candle_ms": candle, "ok": ok,
                           "kernels": c.kernels.iter().map(|k| k.name()).collect::<Vec<_>>() }))
            })();
            match res {
                Ok(v) => {
                    if v["ok"] != json!(true) {
                        // attribute the failure to the first kernel family of the case
                        failed.push(c.kernels[0]);
                    }
                    rows.push(v);
                }
                Err(e) => {
                    println!("{:<56} ERROR {e:#}", c.name);
                    failed.push(c.kernels[0]);
                    rows.push(json!({ "case": c.name, "error": format!("{e:#}"), "ok": false }));
                }
            }
        }
        failed.sort();
        failed.dedup();
        fused::set_all(true);
        Ok((rows, failed))
    }

    // ------------------------------------------------------------------ model profiles

    /// A GPU step run for its time (no result).
    type Step<'a> = Box<dyn Fn() -> Result<()> + 'a>;
    /// A step captured as a CUDA graph: its result tensors.
    type GraphBody<'a> = Box<dyn FnMut() -> candle_core::Result<Vec<Tensor>> + 'a>;

    /// Shared procedure: the native replan (fused on / all off), forwards, op breakdown, graphs.
    struct Workload<'a> {
        model: &'static str,
        /// (floor, target, official eager, official torch.compile) ms per replan (baselines.md).
        refs: (f64, f64, f64, f64),
        replan: Step<'a>,
        /// (label, calls per replan, one forward)
        forwards: Vec<(&'static str, usize, Step<'a>)>,
        /// (label, one block, the whole block stack as a graph-capturable step)
        blocks: Vec<(&'static str, Step<'a>, GraphBody<'a>)>,
        build_s: f64,
        weights_bytes: u64,
    }

    fn run_workload(dev: &Device, opts: &Opts, w: Workload) -> Result<Value> {
        let (floor, target, eager_ref, compile_ref) = w.refs;
        println!("\n== {} (weights {:.2} GB bf16, built in {:.1} s)", w.model, w.weights_bytes as f64 / 1e9, w.build_s);
        let mut out = json!({ "weights_gb": w.weights_bytes as f64 / 1e9, "build_s": w.build_s,
                              "floor_ms": floor, "target_ms": target, "official_eager_ms": eager_ref,
                              "official_compile_ms": compile_ref });
        // warm-up: JIT of every kernel module, cuBLAS heuristics, pool growth
        fused::set_all(true);
        let t0 = Instant::now();
        (w.replan)()?;
        dev.synchronize()?;
        let first = t0.elapsed().as_secs_f64() * 1e3;
        (w.replan)()?;
        dev.synchronize()?;
        cuda::reset_peak_memory(dev)?;
        let base = cuda::memory(dev)?;
        let (med, all) = gpu_ms(dev, 0, opts.reps, || (w.replan)())?;
        let peak = cuda::memory(dev)?;
        let mut walls = Vec::new();
        for _ in 0..3 {
            let t = Instant::now();
            (w.replan)()?;
            dev.synchronize()?;
            walls.push(t.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "native replan (fused): {med:.2} ms GPU (median of {}, min {:.2}; wall+sync {:.2} ms; first call {first:.0} ms) | floor {floor} | target {target} | official eager {eager_ref} / compile {compile_ref}",
            opts.reps,
            min(&all),
            median(&walls)
        );
        println!(
            "memory: weights+condition {:.2} GiB in use before the replan, replan peak {:.2} GiB (pool high-water), device used {:.2} GiB",
            base.used_bytes as f64 / GIB,
            peak.peak_used_bytes as f64 / GIB,
            peak.device_used_bytes as f64 / GIB
        );
        out["replan"] = json!({ "gpu_ms_median": med, "gpu_ms_min": min(&all), "gpu_ms_all": all, "wall_sync_ms": median(&walls),
                                "first_call_ms": first, "reps": opts.reps, "warmup": 2 });
        out["memory"] = json!({ "in_use_before_gib": base.used_bytes as f64 / GIB, "peak_used_gib": peak.peak_used_bytes as f64 / GIB,
                                "peak_reserved_gib": peak.peak_reserved_bytes as f64 / GIB, "device_used_gib": peak.device_used_bytes as f64 / GIB,
                                "method": "default memory pool USED_MEM_HIGH (cuMemAllocAsync), reset after warm-up" });
        // candle baseline: every fused kernel off
        if opts.baseline_reps > 0 {
            fused::set_all(false);
            let r = gpu_ms(dev, 1, opts.baseline_reps, || (w.replan)());
            fused::set_all(true);
            let (bmed, ball) = r?;
            println!(
                "native replan, fused kernels off (candle ops): {bmed:.2} ms GPU (median of {}) -> kernels buy {:.2}x",
                opts.baseline_reps,
                bmed / med
            );
            out["replan_candle"] = json!({ "gpu_ms_median": bmed, "gpu_ms_all": ball });
        }
        // the same with candle's small-upload cache on (no pageable H2D copy, hence no stream
        // drain, per broadcast/strided op); kept on for everything below
        let _cache = cuda::param_cache(dev)?;
        (w.replan)()?;
        let (cmed, call) = gpu_ms(dev, 1, opts.reps, || (w.replan)())?;
        let mut cwalls = Vec::new();
        for _ in 0..3 {
            let t = Instant::now();
            (w.replan)()?;
            dev.synchronize()?;
            cwalls.push(t.elapsed().as_secs_f64() * 1e3);
        }
        println!(
            "native replan (fused + small-upload cache): {cmed:.2} ms GPU (median of {}, min {:.2}; wall+sync {:.2} ms)",
            opts.reps,
            min(&call),
            median(&cwalls)
        );
        out["replan_param_cache"] = json!({ "gpu_ms_median": cmed, "gpu_ms_min": min(&call), "gpu_ms_all": call,
                                            "wall_sync_ms": median(&cwalls) });
        // what each kernel family buys in context: the replan with that family alone switched off
        let mut abl = serde_json::Map::new();
        let mut parts = Vec::new();
        for k in Kernel::ALL {
            if !fused::is_enabled(k) {
                continue;
            }
            fused::set_enabled(k, false);
            let r = gpu_ms(dev, 1, 2, || (w.replan)());
            fused::set_enabled(k, true);
            let (kmed, _) = r?;
            parts.push(format!("{} +{:.1}", k.name(), kmed - cmed));
            abl.insert(k.name().into(), json!({ "replan_ms_without": kmed, "saves_ms": kmed - cmed }));
        }
        println!("  replan ms added by switching one kernel family off: {}", parts.join(", "));
        out["ablation"] = Value::Object(abl);
        // forwards: eager GPU time, device-bound time (spin-prefilled), host enqueue, op breakdown
        let mut fwd = serde_json::Map::new();
        let mut sum_eager = 0.0;
        let mut sum_dev = 0.0;
        for (label, calls, f) in &w.forwards {
            let (eager, _) = gpu_ms(dev, 1, 5, f)?;
            let (dbound, host, ops) = device_bound(dev, 400.0, f)?;
            sum_eager += eager * *calls as f64;
            sum_dev += dbound * *calls as f64;
            println!(
                "  {label} x{calls}: eager {eager:.3} ms, device-bound {dbound:.3} ms, host enqueue {host:.3} ms; ops: {}",
                ops_line(&ops, dbound)
            );
            fwd.insert(
                (*label).into(),
                json!({ "calls_per_replan": calls, "eager_ms": eager, "device_bound_ms": dbound,
                                                 "host_enqueue_ms": host, "ops": ops_json(&ops, dbound) }),
            );
        }
        println!("  sum over the replan's forwards: eager {sum_eager:.2} ms, device-bound {sum_dev:.2} ms");
        out["forwards"] = Value::Object(fwd);
        out["forwards_sum"] = json!({ "eager_ms": sum_eager, "device_bound_ms": sum_dev });
        // one block (breakdown) and the whole stack as a CUDA graph
        let mut blk = serde_json::Map::new();
        for (label, one, mut stack) in w.blocks {
            let (eager1, _) = gpu_ms(dev, 1, 5, &one)?;
            let (dev1, host1, ops1) = device_bound(dev, 100.0, &one)?;
            println!(
                "  {label} one block: eager {eager1:.3} ms, device-bound {dev1:.3} ms, host {host1:.3} ms; ops: {}",
                ops_line(&ops1, dev1)
            );
            let (stack_eager, _) = gpu_ms(dev, 1, 3, || stack().map(|_| ()).map_err(anyhow::Error::from))?;
            let graph = match GraphStep::capture(dev, 2, &mut stack) {
                Ok(g) => {
                    let (replay, _) = gpu_ms(dev, 2, 5, || Ok(g.replay()?))?;
                    // the replay computes what the eager stack computes
                    let eager_out = stack()?;
                    g.replay()?;
                    let (e, _) = rel_err(&g.outputs()[0], &eager_out[0])?;
                    println!("  {label} block stack: eager {stack_eager:.3} ms, CUDA graph replay {replay:.3} ms ({:.2}x), replay vs eager rel {e:.1e}", stack_eager / replay);
                    json!({ "replay_ms": replay, "replay_vs_eager_rel": e })
                }
                Err(e) => {
                    println!("  {label} block stack: eager {stack_eager:.3} ms, CUDA graph capture FAILED: {e}");
                    json!({ "error": e.to_string() })
                }
            };
            blk.insert(label.into(), json!({ "one_block_eager_ms": eager1, "one_block_device_bound_ms": dev1, "one_block_host_ms": host1,
                                             "one_block_ops": ops_json(&ops1, dev1), "stack_eager_ms": stack_eager, "graph": graph }));
        }
        out["blocks"] = Value::Object(blk);
        Ok(out)
    }

    fn summary_line(model: &str, v: &Value) -> String {
        let g = |p: &str| v.pointer(p).and_then(Value::as_f64).unwrap_or(f64::NAN);
        format!(
            "{model:<8} native replan {:7.2} ms (+cache {:7.2}; candle ops {:7.2}) | forwards device-bound {:7.2} | floor {:5.1} target {:5.1} | official eager {:6.0} compile {:5.0} | peak {:5.2} GiB",
            g("/replan/gpu_ms_median"),
            g("/replan_param_cache/gpu_ms_median"),
            g("/replan_candle/gpu_ms_median"),
            g("/forwards_sum/device_bound_ms"),
            g("/floor_ms"),
            g("/target_ms"),
            g("/official_eager_ms"),
            g("/official_compile_ms"),
            g("/memory/peak_used_gib"),
        )
    }

    fn weights_in_use(dev: &Device) -> Result<u64> {
        dev.synchronize()?;
        Ok(cuda::memory(dev)?.used_bytes)
    }

    fn profile_cosmos(dev: &Device, opts: &Opts) -> Result<Value> {
        use wamachine_cosmos::denoiser::{Denoiser, NoisyLatent};
        use wamachine_cosmos::{sampler, Config, CosmosDit};
        let before = weights_in_use(dev)?;
        let t0 = Instant::now();
        let cfg = Config::libero_2b();
        let dit = CosmosDit::new(&cfg, device_vb(dev, 1)?)?;
        dev.synchronize()?;
        let build_s = t0.elapsed().as_secs_f64();
        let weights = weights_in_use(dev)? - before;
        let den = Denoiser::new(dit);
        let mut rng = SeededNoise::new(7);
        let shape = cfg.layout.latent_shape(&cfg, 1);
        let text = rng.standard_normal((1, 512, cfg.crossattn_emb_channels), dev)?;
        let clean = rng.standard_normal(shape, dev)?;
        let eps = rng.standard_normal(shape, dev)?;
        let cond = den.prepare(&text, &clean, None)?; // text K/V once per instruction
        let solver = sampler::solver(&cfg.sampler)?;
        let sigma0 = 80.0;
        let noisy = NoisyLatent::new(eps.affine(sigma0, 0.0)?, sigma0)?;
        let (input, _) = den.precondition(&noisy, &cond)?;
        let dit = den.dit();
        let (h0, ctx) = dit.embed(&input, cond.dit())?;
        let l = dit.num_layers();
        let w = Workload {
            model: "cosmos",
            refs: (42.8, 56.0, 286.0, 88.2),
            replan: Box::new(|| {
                // a new observation rebinds the clean latents; text K/V stay cached
                let c = cond.rebind(&clean)?;
                sampler::sample(&den, &c, &solver, &eps)?;
                Ok(())
            }),
            forwards: vec![("dit forward", 5, Box::new(|| Ok(dit.forward(&input, cond.dit()).map(|_| ())?)))],
            blocks: vec![(
                "dit",
                Box::new(|| Ok(dit.blocks(h0.clone(), 0..1, &ctx, cond.dit()).map(|_| ())?)),
                Box::new(|| hidden_out(dit.blocks(h0.clone(), 0..l, &ctx, cond.dit())?)),
            )],
            build_s,
            weights_bytes: weights,
        };
        run_workload(dev, opts, w)
    }

    fn hidden_out(h: Hidden) -> candle_core::Result<Vec<Tensor>> {
        Ok(h.iter().map(|(_, t)| t.clone()).collect())
    }

    fn profile_fastwam(dev: &Device, opts: &Opts) -> Result<Value> {
        use wamachine_fastwam::{idm, Config, FastWam, StepInput};
        use wamachine_solver::SchedulePrecision;
        let before = weights_in_use(dev)?;
        let t0 = Instant::now();
        let cfg = Config::libero();
        let model = FastWam::new(&cfg, device_vb(dev, 2)?)?;
        dev.synchronize()?;
        let build_s = t0.elapsed().as_secs_f64();
        let weights = weights_in_use(dev)? - before;
        let s = cfg.sizes.clone();
        let mut rng = SeededNoise::new(8);
        let text = rng.standard_normal((1, s.text_len, cfg.video.text_dim), dev)?;
        let proprio = rng.standard_normal((1, cfg.proprio_dim), dev)?;
        let vnoise =
            rng.standard_normal((1, cfg.video.in_dim, s.latent_frames, s.latent_height, s.latent_width), dev)?;
        let first = vnoise.narrow(2, 0, 1)?.contiguous()?;
        let anoise = rng.standard_normal((1, s.action_horizon, cfg.action.action_dim), dev)?;
        let context = model.context(&text, &proprio)?;
        let vcond = model.video_condition(&context, (s.latent_frames, s.latent_height, s.latent_width))?;
        let prefill = model.prefill(&vnoise, &vcond)?;
        let acond = model.action_condition(&context, prefill)?;
        let vin = StepInput { latent: vnoise.clone(), t: 882.3529 };
        let ain = StepInput { latent: anoise.clone(), t: 882.3529 };
        let (vh0, vctx) = model.video().embed(&vin, &vcond)?;
        let (ah0, actx) = model.action().embed(&ain, &acond)?;
        let (lv, la) = (model.video().num_layers(), model.action().num_layers());
        let w = Workload {
            model: "fastwam",
            refs: (45.5, 59.0, 844.0, 345.0),
            replan: Box::new(|| {
                let c = model.context(&text, &proprio)?;
                idm::replan(&model, &c, &first, &vnoise, &anoise, SchedulePrecision::F32)?;
                Ok(())
            }),
            forwards: vec![
                ("video forward", 10, Box::new(|| Ok(model.video().forward(&vin, &vcond).map(|_| ())?))),
                ("prefill", 1, Box::new(|| Ok(model.prefill(&vnoise, &vcond).map(|_| ())?))),
                ("action forward", 10, Box::new(|| Ok(model.action().forward(&ain, &acond).map(|_| ())?))),
            ],
            blocks: vec![
                (
                    "video",
                    Box::new(|| Ok(model.video().blocks(vh0.clone(), 0..1, &vctx, &vcond).map(|_| ())?)),
                    Box::new(|| hidden_out(model.video().blocks(vh0.clone(), 0..lv, &vctx, &vcond)?)),
                ),
                (
                    "action",
                    Box::new(|| Ok(model.action().blocks(ah0.clone(), 0..1, &actx, &acond).map(|_| ())?)),
                    Box::new(|| hidden_out(model.action().blocks(ah0.clone(), 0..la, &actx, &acond)?)),
                ),
            ],
            build_s,
            weights_bytes: weights,
        };
        run_workload(dev, opts, w)
    }

    fn profile_motus(dev: &Device, opts: &Opts) -> Result<Value> {
        use wamachine_motus::{Config, Motus, MotusInput, MotusSolver, VlmFeatures};
        use wamachine_solver::FlowConfig;
        let before = weights_in_use(dev)?;
        let t0 = Instant::now();
        let cfg = Config::robotwin2();
        let model = Motus::new(&cfg, device_vb(dev, 3)?)?;
        dev.synchronize()?;
        let build_s = t0.elapsed().as_secs_f64();
        let weights = weights_in_use(dev)? - before;
        let mut rng = SeededNoise::new(9);
        let v = &cfg.video;
        let vlm = VlmFeatures::new(rng.standard_normal((1, 190, cfg.und.vlm_dim), dev)?)?;
        let t5 = rng.standard_normal((1, 80, v.text_dim), dev)?;
        let text = Arc::new(model.text_context(&t5)?); // once per instruction
        let state = rng.standard_normal((1, cfg.action.state_dim), dev)?;
        let c0 = rng.standard_normal((1, v.in_dim, 1, 24, 20), dev)?;
        let nv = rng.standard_normal((1, v.in_dim, 3, 24, 20), dev)?;
        let na = rng.standard_normal((1, cfg.action.num_actions, cfg.action.action_dim), dev)?;
        let cond = model.condition(&vlm, text.clone(), &state, &c0, 3)?;
        let input = MotusInput { video: nv.clone(), action: na.clone(), t_video: 700.0, t_action: 700.0 };
        let (h0, ctx) = model.embed(&input, &cond)?;
        let l = model.num_layers();
        let w = Workload {
            model: "motus",
            refs: (51.0, 72.0, 1350.0, 1854.0),
            replan: Box::new(|| {
                // per replan: the VLM features → und stream, state token, RoPE (VLM itself excluded)
                let c = model.condition(&vlm, text.clone(), &state, &c0, 3)?;
                let solver = MotusSolver::new(FlowConfig::motus(), &c)?;
                let end = solver.run(&model, &c, solver.start(&nv, &na, 0)?, |_, _| {})?;
                solver.sample(&end)?;
                Ok(())
            }),
            forwards: vec![("joint forward", 10, Box::new(|| Ok(model.forward(&input, &cond).map(|_| ())?)))],
            blocks: vec![(
                "groups",
                Box::new(|| Ok(model.blocks(h0.clone(), 0..1, &ctx, &cond).map(|_| ())?)),
                Box::new(|| hidden_out(model.blocks(h0.clone(), 0..l, &ctx, &cond)?)),
            )],
            build_s,
            weights_bytes: weights,
        };
        run_workload(dev, opts, w)
    }

    // ------------------------------------------------------------------ GEMM shapes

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

    /// The table of `gemm` (module docs): per shape `(label, M, K, N)`, the variants' µs and
    /// TFLOP/s (`2·M·K·N` per call; the padded and fused rows count the useful work only).
    fn gemm(dev: &Device) -> Result<Vec<Value>> {
        use candle_core::Module;
        use wamachine_core::nn;
        println!(
            "\n== bf16 GEMMs at the DiTs' shapes: x [M,K] times w [N,K]ᵀ (µs per call, TFLOP/s of the useful work)"
        );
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
        let rand =
            |dims: &[usize]| -> Result<Tensor> { Ok(Tensor::randn(0f32, 1f32, dims, dev)?.to_dtype(DType::BF16)?) };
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

    // ------------------------------------------------------------------ accuracy guard

    fn errs(label: &str, gpu: &Tensor, cpu: &Tensor, out: &mut BTreeMap<String, f64>) -> Result<()> {
        let (e, m) = rel_err(gpu, cpu)?;
        println!("  {label:<40} rel {e:.3e}  max|d|/max|ref| {m:.3e}");
        out.insert(format!("{label}.rel"), e);
        out.insert(format!("{label}.max_rel"), m);
        Ok(())
    }

    fn golden(dir: &str, id: &str) -> Result<wamachine_core::golden::Golden> {
        wamachine_core::golden::Golden::open(format!("{dir}/{id}")).with_context(|| format!("golden {dir}/{id}"))
    }

    /// CUDA-graph replay ([`BlockGraphs`]) against eager blocks on the same GPU inputs: each
    /// case is `(input, condition)`; odd cases run the blocks as two graphs (a split at L/2),
    /// and the cases switch condition, so the rebinding of step and condition is exercised.
    /// Returns the largest relative error of any stream over the cases.
    fn graph_vs_eager<D>(dit: &D, cases: &[(&D::Input, &D::Condition)]) -> Result<f64>
    where
        D: SplitDit,
        D::Context: GraphInput,
        D::Condition: GraphInput,
    {
        let dev = match cases.first() {
            Some((_, c)) => c.tensors().first().map(|t| t.device().clone()).context("an empty condition")?,
            None => bail!("no cases"),
        };
        let graphs = BlockGraphs::new(&dev);
        let n = dit.num_layers();
        let run = |h: &Hidden, l: std::ops::Range<usize>, s: &D::Context, c: &D::Condition| {
            graphs.run(h, l, s, c, |h, l, s, c| dit.blocks(h, l, s, c))
        };
        let mut worst: f64 = 0.0;
        for (i, (input, cond)) in cases.iter().enumerate() {
            let (h, step) = dit.embed(input, cond)?;
            let eager = dit.blocks(h.clone(), 0..n, &step, cond)?;
            let replay = if i % 2 == 0 {
                run(&h, 0..n, &step, cond)?
            } else {
                let mid = run(&h, 0..n / 2, &step, cond)?;
                run(&mid, n / 2..n, &step, cond)?
            };
            for ((_, e), (_, r)) in eager.iter().zip(replay.iter()) {
                worst = worst.max(rel_err(r, e)?.0);
            }
        }
        Ok(worst)
    }

    fn guard_cosmos(dev: &Device, dir: &str) -> Result<Value> {
        use wamachine_cosmos::denoiser::Denoiser;
        use wamachine_cosmos::net::DitInput;
        use wamachine_cosmos::verify::load_golden;
        use wamachine_cosmos::{sampler, Config};
        println!("\n== accuracy guard cosmos: bf16 GPU vs f32 CPU (golden small config)");
        let g = golden(dir, "cosmos")?;
        let cfg = Config::from_golden_json(g.config()).map_err(|e| anyhow::anyhow!("{e}"))?;
        let mut out = BTreeMap::new();
        let run = |device: &Device, dtype: DType| -> Result<(Tensor, Tensor)> {
            let dit = load_golden(g.dir(), &cfg, dtype, device).map_err(|e| anyhow::anyhow!("{e}"))?;
            let t = |n: &str| -> Result<Tensor> { Ok(g.tensor(n)?.to_device(device)?) };
            let cond = dit.prepare(
                &t("dit.in.crossattn_emb")?,
                &t("dit.in.condition_mask")?,
                Some(&t("dit.in.padding_mask")?),
            )?;
            let f = dit.forward(&DitInput { x: t("dit.in.x")?, timesteps: t("dit.in.timesteps")? }, &cond)?;
            let den = Denoiser::new(dit);
            let pc =
                den.prepare(&t("den.in.crossattn_emb")?, &t("den.in.gt_frames")?, Some(&t("den.in.padding_mask")?))?;
            let solver = sampler::solver(&cfg.sampler)?;
            let eps = sampler::official_noise(
                cfg.sampler.noise_seed,
                g.tensor("smp.in.x_sigma_max")?.shape().clone(),
                device,
            )?;
            let s = sampler::sample(&den, &pc, &solver, &eps)?;
            Ok((f, s))
        };
        let (fg, sg) = run(dev, DType::BF16)?;
        let (fc, sc) = run(&Device::Cpu, DType::F32)?;
        errs("dit forward (B=2)", &fg, &fc, &mut out)?;
        errs("5-call sample", &sg, &sc, &mut out)?;
        // CUDA graphs vs eager, bf16 GPU: two conditions (the second from a scaled text context)
        let dit = load_golden(g.dir(), &cfg, DType::BF16, dev).map_err(|e| anyhow::anyhow!("{e}"))?;
        let t = |n: &str| -> Result<Tensor> { Ok(g.tensor(n)?.to_device(dev)?) };
        let cond = |text: Tensor| -> Result<wamachine_cosmos::net::Condition> {
            Ok(dit.prepare(&text, &t("dit.in.condition_mask")?, Some(&t("dit.in.padding_mask")?))?)
        };
        let (ca, cb) = (cond(t("dit.in.crossattn_emb")?)?, cond((t("dit.in.crossattn_emb")? * 0.5)?)?);
        let i1 = DitInput { x: t("dit.in.x")?, timesteps: t("dit.in.timesteps")? };
        let i2 = DitInput { x: (t("dit.in.x")? * 0.7)?, timesteps: (t("dit.in.timesteps")? * 0.5)? };
        let e = graph_vs_eager(&dit, &[(&i1, &ca), (&i2, &cb), (&i1, &ca), (&i2, &ca)])?;
        println!("  {:<40} rel {e:.3e}", "blocks, CUDA graphs vs eager");
        out.insert("blocks graph vs eager.rel".into(), e);
        Ok(serde_json::to_value(out)?)
    }

    fn guard_fastwam(dev: &Device, dir: &str) -> Result<Value> {
        use wamachine_fastwam::verify::checkpoint_file;
        use wamachine_fastwam::{idm, Config, FastWam, StepInput};
        use wamachine_solver::SchedulePrecision;
        println!("\n== accuracy guard fastwam: bf16 GPU vs f32 CPU (golden small config)");
        let g = golden(dir, "fastwam")?;
        let cfg = Config::from_golden_json(g.config()).map_err(|e| anyhow::anyhow!("{e}"))?;
        let s = cfg.sizes.clone();
        let mut rng = SeededNoise::new(5);
        let vshape = (1, cfg.video.in_dim, s.latent_frames, s.latent_height, s.latent_width);
        let vnoise = rng.standard_normal(vshape, &Device::Cpu)?;
        let anoise = rng.standard_normal((1, s.action_horizon, cfg.action.action_dim), &Device::Cpu)?;
        let mut out = BTreeMap::new();
        let run = |device: &Device, dtype: DType| -> Result<(Tensor, Tensor, Tensor)> {
            let m = FastWam::load(&cfg, checkpoint_file(&g), dtype, device)?;
            let ctx = m.context(
                &g.tensor("in.context_text")?.to_device(device)?,
                &g.tensor("in.proprio")?.to_device(device)?,
            )?;
            let vn = vnoise.to_device(device)?;
            let first = vn.narrow(2, 0, 1)?.contiguous()?;
            let vcond = m.video_condition(&ctx, (s.latent_frames, s.latent_height, s.latent_width))?;
            let v1 = m.video().forward(&StepInput { latent: vn.clone(), t: 882.3529 }, &vcond)?;
            let r = idm::replan(&m, &ctx, &first, &vn, &anoise.to_device(device)?, SchedulePrecision::F32)?;
            Ok((v1, r.video, r.actions))
        };
        let (vg, rvg, rag) = run(dev, DType::BF16)?;
        let (vc, rvc, rac) = run(&Device::Cpu, DType::F32)?;
        errs("video forward", &vg, &vc, &mut out)?;
        errs("replan video latent", &rvg, &rvc, &mut out)?;
        errs("replan actions", &rag, &rac, &mut out)?;
        // CUDA graphs vs eager, bf16 GPU: two conditions (the second from a scaled context)
        let m = FastWam::load(&cfg, checkpoint_file(&g), DType::BF16, dev)?;
        let ctx_a =
            m.context(&g.tensor("in.context_text")?.to_device(dev)?, &g.tensor("in.proprio")?.to_device(dev)?)?;
        let ctx_b = (&ctx_a * 0.5)?;
        let latent = (s.latent_frames, s.latent_height, s.latent_width);
        let (va, vb) = (m.video_condition(&ctx_a, latent)?, m.video_condition(&ctx_b, latent)?);
        let vn = vnoise.to_device(dev)?;
        let (i1, i2) = (StepInput { latent: vn.clone(), t: 882.3529 }, StepInput { latent: (&vn * 0.7)?, t: 555.5 });
        let e = graph_vs_eager(m.video(), &[(&i1, &va), (&i2, &vb), (&i1, &va), (&i2, &va)])?;
        println!("  {:<40} rel {e:.3e}", "video blocks, CUDA graphs vs eager");
        out.insert("video blocks graph vs eager.rel".into(), e);
        // the prefill's blocks as one graph vs eager, alternating latents and conditions
        let graphs = BlockGraphs::new(dev);
        let mut e: f64 = 0.0;
        for (latent, cond) in [(&i1.latent, &va), (&i2.latent, &vb), (&i1.latent, &va)] {
            let (replay, eager) = (m.video().prefill_graphed(&graphs, latent, cond)?, m.prefill(latent, cond)?);
            for (r, x) in replay.tensors().into_iter().zip(eager.tensors()) {
                e = e.max(rel_err(r, x)?.0);
            }
        }
        println!("  {:<40} rel {e:.3e}", "prefill K/V, CUDA graph vs eager");
        out.insert("prefill graph vs eager.rel".into(), e);
        let (aa, ab) = (
            m.action_condition(&ctx_a, m.prefill(&vn, &va)?)?,
            m.action_condition(&ctx_b, m.prefill(&(&vn * 0.7)?, &vb)?)?,
        );
        let an = anoise.to_device(dev)?;
        let (j1, j2) = (StepInput { latent: an.clone(), t: 882.3529 }, StepInput { latent: (&an * 0.7)?, t: 555.5 });
        let e = graph_vs_eager(m.action(), &[(&j1, &aa), (&j2, &ab), (&j1, &aa), (&j2, &aa)])?;
        println!("  {:<40} rel {e:.3e}", "action blocks, CUDA graphs vs eager");
        out.insert("action blocks graph vs eager.rel".into(), e);
        Ok(serde_json::to_value(out)?)
    }

    fn guard_motus(dev: &Device, dir: &str) -> Result<Value> {
        use wamachine_motus::verify::CHECKPOINT_FILES;
        use wamachine_motus::{load, Config, MotusInput, MotusSolver, VlmFeatures};
        use wamachine_solver::FlowConfig;
        println!("\n== accuracy guard motus: bf16 GPU vs f32 CPU (golden small config)");
        let g = golden(dir, "motus")?;
        let cfg = Config::from_golden_json(g.config()).map_err(|e| anyhow::anyhow!("{e}"))?;
        let path =
            CHECKPOINT_FILES.iter().map(|f| g.dir().join(f)).find(|p| p.exists()).context("motus golden checkpoint")?;
        let mut out = BTreeMap::new();
        let run = |device: &Device, dtype: DType| -> Result<(Tensor, Tensor, Tensor)> {
            let m = load(&cfg, &path, dtype, device)?;
            let t = |n: &str| -> Result<Tensor> { Ok(g.tensor(n)?.to_device(device)?) };
            let vlm = VlmFeatures::new(t("vlm.last_hidden")?)?;
            let text = Arc::new(m.text_context(&t("in.t5_emb")?)?);
            let video = t("in.video_latent")?;
            let cond = m.condition(&vlm, text, &t("in.state")?, &t("in.cond_latent")?, video.dim(2)?)?;
            let tt = f64::from(g.tensor("in.t_scaled")?.flatten_all()?.to_vec1::<f32>()?[0]);
            let o =
                m.forward(&MotusInput { video, action: t("in.action_latent")?, t_video: tt, t_action: tt }, &cond)?;
            let solver = MotusSolver::new(FlowConfig::motus(), &cond)?;
            let end = solver.run(
                &m,
                &cond,
                solver.start(&t("infer.noise_video")?, &t("infer.noise_action")?, 0)?,
                |_, _| {},
            )?;
            let (_, actions) = solver.sample(&end)?;
            Ok((o.video, o.action, actions))
        };
        let (vg, ag, rg) = run(dev, DType::BF16)?;
        let (vc, ac, rc) = run(&Device::Cpu, DType::F32)?;
        errs("joint forward video velocity", &vg, &vc, &mut out)?;
        errs("joint forward action velocity", &ag, &ac, &mut out)?;
        errs("10-step inference actions", &rg, &rc, &mut out)?;
        // CUDA graphs vs eager, bf16 GPU: two conditions (the second from scaled VLM features)
        let m = load(&cfg, &path, DType::BF16, dev)?;
        let t = |n: &str| -> Result<Tensor> { Ok(g.tensor(n)?.to_device(dev)?) };
        let text = Arc::new(m.text_context(&t("in.t5_emb")?)?);
        let video = t("in.video_latent")?;
        let frames = video.dim(2)?;
        let cond = |vlm: Tensor| -> Result<wamachine_motus::Condition> {
            Ok(m.condition(&VlmFeatures::new(vlm)?, text.clone(), &t("in.state")?, &t("in.cond_latent")?, frames)?)
        };
        let (ca, cb) = (cond(t("vlm.last_hidden")?)?, cond((t("vlm.last_hidden")? * 0.5)?)?);
        let tt = f64::from(g.tensor("in.t_scaled")?.flatten_all()?.to_vec1::<f32>()?[0]);
        let i1 = MotusInput { video: video.clone(), action: t("in.action_latent")?, t_video: tt, t_action: tt };
        let i2 = MotusInput {
            video: (&video * 0.7)?,
            action: (t("in.action_latent")? * 0.7)?,
            t_video: tt * 0.5,
            t_action: tt * 0.5,
        };
        let e = graph_vs_eager(&m, &[(&i1, &ca), (&i2, &cb), (&i1, &ca), (&i2, &ca)])?;
        println!("  {:<40} rel {e:.3e}", "joint groups, CUDA graphs vs eager");
        out.insert("groups graph vs eager.rel".into(), e);
        Ok(serde_json::to_value(out)?)
    }

    // ------------------------------------------------------------------ O2A breakdown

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

    fn o2a(dev: &Device, model: &str, opts: &Opts) -> Result<Value> {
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
        Ok(
            json!({ "tokens": len, "image_tokens": merged, "weights_bytes": bytes, "peak_pool_bytes": peak, "forward": r }),
        )
    }
}
