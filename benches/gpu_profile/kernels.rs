//! Kernel checks: every fused kernel against its CPU reference (the candle-op composition in f32
//! on the same bf16-rounded random inputs), a repeatability check, and its GPU time against the
//! candle ops it replaces.
//!
//! One builder per kernel family adds its cases; all of them draw their inputs from one seeded
//! stream in a fixed order, so every case sees the same inputs on every run.

use anyhow::Result;
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::VarBuilder;
use serde_json::{json, Value};
use wamachine_core::nn::fused::{self, Kernel};
use wamachine_core::nn::{self as nn, RopeAxis, RopeFreqs, RopePairing, RopeTable};
use wamachine_solver::SeededNoise;

use crate::timing::{gpu_ms, pair, rel_err};

const BF: DType = DType::BF16;

/// One call of a case, on the GPU or its CPU reference.
type Call = Box<dyn Fn() -> candle_core::Result<Tensor>>;

struct Case {
    name: String,
    tol: f64,
    /// GPU result with the fused kernels on.
    gpu: Call,
    /// The same call on the CPU in f32 (reference).
    cpu: Call,
    /// Kernel families the case exercises (disabled for the candle-ops timing).
    kernels: Vec<Kernel>,
}

impl Case {
    fn new(
        name: impl Into<String>,
        tol: f64,
        kernels: Vec<Kernel>,
        gpu: impl Fn() -> candle_core::Result<Tensor> + 'static,
        cpu: impl Fn() -> candle_core::Result<Tensor> + 'static,
    ) -> Self {
        Self { name: name.into(), tol, gpu: Box::new(gpu), cpu: Box::new(cpu), kernels }
    }

    /// The same call `f` on the GPU inputs and on their CPU reference inputs.
    fn same<T: 'static>(
        name: impl Into<String>,
        tol: f64,
        kernels: Vec<Kernel>,
        gpu: T,
        cpu: T,
        f: impl Fn(&T) -> candle_core::Result<Tensor> + Copy + 'static,
    ) -> Self {
        Self::new(name, tol, kernels, move || f(&gpu), move || f(&cpu))
    }
}

/// `f` with the cuBLASLt linear off: the GEMM + bias-kernel path it replaces.
fn without_lt(f: impl FnOnce() -> candle_core::Result<Tensor>) -> candle_core::Result<Tensor> {
    let on = fused::is_enabled(Kernel::LtGemm);
    fused::set_enabled(Kernel::LtGemm, false);
    let r = f();
    fused::set_enabled(Kernel::LtGemm, on);
    r
}

/// `f` with the kernel family `off` switched off, then on again.
fn with_off(off: Kernel, f: impl FnOnce() -> candle_core::Result<Tensor>) -> candle_core::Result<Tensor> {
    fused::set_enabled(off, false);
    let r = f();
    fused::set_enabled(off, true);
    r
}

/// Adds the cases of one kernel family, drawing their inputs from the seeded stream.
type Builder = fn(&mut SeededNoise, &Device, &mut Vec<Case>) -> Result<()>;

/// Runs every case: the rows of the table (JSON) and the kernel families whose check failed.
pub fn kernels(dev: &Device) -> Result<(Vec<Value>, Vec<Kernel>)> {
    println!("\n== fused kernels: GPU vs CPU f32 reference (same bf16-rounded inputs), GPU time fused vs candle ops");
    let mut rng = SeededNoise::new(2024);
    let mut cases: Vec<Case> = Vec::new();
    let builders: [Builder; 11] = [
        attention,
        attention_strided,
        joint_attention,
        modulation_cosmos,
        modulation_fastwam,
        rms_norm,
        linear_bias_act,
        elementwise,
        lt_gemm,
        rope,
        norm_rope_heads,
    ];
    for add in builders {
        add(&mut rng, dev, &mut cases)?;
    }
    Ok(run_cases(dev, &cases))
}

/// Checks and times each case, printing one line each.
fn run_cases(dev: &Device, cases: &[Case]) -> (Vec<Value>, Vec<Kernel>) {
    let mut rows = Vec::new();
    let mut failed: Vec<Kernel> = Vec::new();
    println!("{:<56} {:>10} {:>10} {:>10} {:>10} {:>7}", "case", "rel_err", "max_rel", "fused ms", "candle ms", "x");
    for c in cases {
        match check(dev, c) {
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
    (rows, failed)
}

/// One case: error against the reference, repeatability (a second launch must give the same
/// bits), GPU ms fused and with the case's kernel families off.
fn check(dev: &Device, c: &Case) -> Result<Value> {
    fused::set_all(true);
    let g = (c.gpu)()?;
    let r = (c.cpu)()?;
    let (e, emax) = rel_err(&g, &r)?;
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
}

/// q, k, v and an optional additive mask.
type Qkvm = (Tensor, Tensor, Tensor, Option<Tensor>);

/// `nn::attention` on the GPU inputs `g` (with the family `off`, if any, switched off around
/// the call) against the CPU inputs `c`.
fn attention_case(name: String, kernels: Vec<Kernel>, off: Option<Kernel>, g: &Qkvm, c: &Qkvm, scale: f64) -> Case {
    let attend = move |(q, k, v, m): &Qkvm| nn::attention(q, k, v, m.as_ref(), scale);
    let (g, c) = (g.clone(), c.clone());
    let gpu = move || match off {
        Some(k) => with_off(k, || attend(&g)),
        None => attend(&g),
    };
    Case::new(name, 1.5e-2, kernels, gpu, move || attend(&c))
}

/// Attention at the model shapes (+ masks, odd sizes), and the same calls with one kernel family
/// off: a same-call A/B of the wide blocks, the key split and the flash kernel itself.
fn attention(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    // the grids of the action and "split" shapes are small: keys split over blocks; those of
    // the Cosmos shapes fill the GPU with 128-row blocks
    let attn_shapes: [(&str, usize, usize, usize, usize, usize, bool); 13] = [
        ("cosmos self 1764", 1, 16, 1764, 1764, 128, false),
        ("cosmos cross 1764x512", 1, 16, 1764, 512, 128, false),
        ("fastwam video 294 ffc-mask", 1, 24, 294, 294, 128, true),
        ("fastwam video cross 294x129", 1, 24, 294, 129, 128, false),
        ("fastwam action 32x326", 1, 24, 32, 326, 128, false),
        ("fastwam action cross 32x129", 1, 24, 32, 129, 128, false),
        ("split masked 40x300 d64", 1, 2, 40, 300, 64, true),
        ("split b2 h3 20x200 d32 mask", 2, 3, 20, 200, 32, true),
        // grids that fill the GPU but use 64-row blocks (masked, D < 128: 128-row blocks are
        // slower there)
        ("full grid masked 300x200 d64", 1, 48, 300, 200, 64, true),
        ("full grid b2 d32 mask 257x130", 2, 24, 257, 130, 32, true),
        ("motus joint 571", 1, 24, 571, 571, 128, false),
        ("golden-like b2 h4 48 d32 mask", 2, 4, 48, 48, 32, true),
        ("odd 77x50 d64 mask", 1, 3, 77, 50, 64, true),
    ];
    for (label, b, h, nq, nk, d, masked) in attn_shapes {
        let (qg, qc) = pair(rng, (b, h, nq, d), BF, dev)?;
        let (kg, kc) = pair(rng, (b, h, nk, d), BF, dev)?;
        let (vg, vc) = pair(rng, (b, h, nk, d), BF, dev)?;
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
        let (g, c) = ((qg, kg, vg, mask_g), (qc, kc, vc, mask_c));
        let split = label.contains("action") || label.starts_with("split");
        let wide = label.starts_with("cosmos");
        let mut families = vec![Kernel::FlashAttention, Kernel::Softmax];
        families.extend(split.then_some(Kernel::SplitKeys));
        families.extend(wide.then_some(Kernel::FlashWide));
        let case =
            |name: String, kernels: Vec<Kernel>, off: Option<Kernel>| attention_case(name, kernels, off, &g, &c, scale);
        cases.push(case(format!("attention {label} [{b},{h},{nq},{nk},{d}]"), families, None));
        let flash = || vec![Kernel::FlashAttention, Kernel::Softmax];
        if wide {
            cases.push(case(format!("64-row blocks {label}"), flash(), Some(Kernel::FlashWide)));
        }
        if split {
            // one block per query block and head
            cases.push(case(format!("unsplit keys {label}"), flash(), Some(Kernel::SplitKeys)));
        }
        if masked || label.starts_with("fastwam action") {
            // the unfused fallback: cuBLAS logits + fused softmax
            cases.push(case(format!("softmax path {label}"), vec![Kernel::Softmax], Some(Kernel::FlashAttention)));
        }
    }
    Ok(())
}

/// A strided q ([B, N, H, d] viewed as [B, H, N, d]) on the flash kernel, and strided q/k/v head
/// views (as `split_heads_lazy` / `norm_rope_heads` return them) on the unfused path.
fn attention_strided(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    let (qg, qc) = pair(rng, (1, 200, 8, 128), BF, dev)?;
    let (kg, kc) = pair(rng, (1, 8, 130, 128), BF, dev)?;
    let (vg, vc) = pair(rng, (1, 8, 130, 128), BF, dev)?;
    let s = 1.0 / 128f64.sqrt();
    let (g, c) = ((qg, kg, vg), (qc, kc, vc));
    cases.push(Case::same(
        "attention strided q [1,8,200,130,128]",
        1.5e-2,
        vec![Kernel::FlashAttention],
        g.clone(),
        c.clone(),
        move |(q, k, v)| nn::attention(&q.transpose(1, 2)?, k, v, None, s),
    ));
    let kview = |k: &Tensor| k.transpose(1, 2).and_then(|t| t.contiguous()).and_then(|t| t.transpose(1, 2));
    cases.push(Case::new(
        "softmax path strided q/k/v views",
        1.5e-2,
        vec![Kernel::Softmax],
        move || {
            let (q, k, v) = &g;
            with_off(Kernel::FlashAttention, || nn::attention(&q.transpose(1, 2)?, &kview(k)?, &kview(v)?, None, s))
        },
        move || {
            let (q, k, v) = &c;
            nn::attention(&q.transpose(1, 2)?, k, v, None, s)
        },
    ));
    Ok(())
}

/// Joint attention over segments read in place vs attention over their concatenation:
/// Fast-WAM's action step ([video prefill ; own] keys, own keys a strided head view) and
/// Motus's three experts ([video ; action ; und] for q, k and v).
fn joint_attention(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    let seg = |rng: &mut SeededNoise, n: usize| pair(rng, (1, 24, n, 128), BF, dev);
    let (qg, qc) = seg(rng, 32)?;
    let (kpg, kpc) = seg(rng, 294)?;
    let (vpg, vpc) = seg(rng, 294)?;
    let (kog, koc) = pair(rng, (1, 32, 24, 128), BF, dev)?;
    let (vog, voc) = seg(rng, 32)?;
    let s = 1.0 / 128f64.sqrt();
    cases.push(Case::new(
        "joint attention fastwam action [294 ; 32 strided]",
        1.5e-2,
        vec![Kernel::FlashAttention, Kernel::SplitKeys],
        move || nn::joint_attention(&[&qg], &[&kpg, &kog.transpose(1, 2)?], &[&vpg, &vog], None, s),
        move || {
            let k = Tensor::cat(&[&kpc, &koc.transpose(1, 2)?], 2)?;
            nn::attention(&qc, &k, &Tensor::cat(&[&vpc, &voc], 2)?, None, s)
        },
    ));
    let three = |rng: &mut SeededNoise| -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let (mut g, mut c) = (Vec::new(), Vec::new());
        for n in [490, 49, 32] {
            let (a, b) = seg(rng, n)?;
            g.push(a);
            c.push(b);
        }
        Ok((g, c))
    };
    let ((qg, qc), (kg, kc), (vg, vc)) = (three(rng)?, three(rng)?, three(rng)?);
    fn refs(ts: &[Tensor]) -> Vec<&Tensor> {
        ts.iter().collect()
    }
    cases.push(Case::new(
        "joint attention motus [490 ; 49 ; 32]",
        1.5e-2,
        vec![Kernel::FlashAttention],
        move || nn::joint_attention(&refs(&qg), &refs(&kg), &refs(&vg), None, s),
        move || {
            let cat = |ts: &[Tensor]| Tensor::cat(ts, 2);
            nn::attention(&cat(&qc)?, &cat(&kc)?, &cat(&vc)?, None, s)
        },
    ));
    Ok(())
}

/// LayerNorm, LayerNorm + modulation, modulation and the gated residual add in the Cosmos
/// layout: bf16, per-frame shift/scale/gate rows.
fn modulation_cosmos(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    let (xg, xc) = pair(rng, (1, 9, 14, 14, 2048), BF, dev)?;
    let (mg, mc) = pair(rng, (1, 9, 3 * 2048), BF, dev)?;
    let chunks = |m: &Tensor| -> candle_core::Result<Vec<Tensor>> {
        m.chunk(3, D::Minus1)?.into_iter().map(|c| c.unsqueeze(2)?.unsqueeze(2)).collect()
    };
    let (cg, cc) = (chunks(&mg)?, chunks(&mc)?);
    cases.push(Case::same(
        "layer_norm bf16 [1,9,14,14,2048]",
        1e-2,
        vec![Kernel::LayerNorm],
        xg.clone(),
        xc.clone(),
        |x| nn::layer_norm(x, 1e-6),
    ));
    let (g, c) = ((xg.clone(), cg.clone()), (xc.clone(), cc.clone()));
    cases.push(Case::same(
        "layer_norm+modulate bf16 cosmos per-frame",
        1e-2,
        vec![Kernel::LayerNorm, Kernel::Modulate],
        g.clone(),
        c.clone(),
        |(x, m)| nn::layer_norm_modulate(x, &m[0], &m[1], 1e-6),
    ));
    cases.push(Case::same("modulate bf16 cosmos per-frame", 1e-2, vec![Kernel::Modulate], g, c, |(x, m)| {
        nn::modulate(x, &m[0], &m[1])
    }));
    let (yg, yc) = pair(rng, (1, 9, 14, 14, 2048), BF, dev)?;
    cases.push(Case::same(
        "gated_add bf16 cosmos per-frame",
        1e-2,
        vec![Kernel::GatedAdd],
        (xg, cg, yg),
        (xc, cc, yc),
        |(x, m, y)| nn::gated_add(x, &m[2], y),
    ));
    Ok(())
}

/// LayerNorm + modulation and the gated residual add in the Fast-WAM layout (f32, per-frame
/// rows of the time embedding), and the affine LayerNorm (norm3).
fn modulation_fastwam(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    let f = DType::F32;
    let (hg, hc) = pair(rng, (1, 3, 98, 3072), f, dev)?;
    let (tg, tc) = pair(rng, (3, 6, 3072), f, dev)?;
    let rows = |t: &Tensor, i: usize| t.narrow(1, i, 1).and_then(|c| c.unsqueeze(0));
    let (s_g, c_g, g_g) = (rows(&tg, 3)?, rows(&tg, 4)?, rows(&tg, 5)?);
    let (s_c, c_c, g_c) = (rows(&tc, 3)?, rows(&tc, 4)?, rows(&tc, 5)?);
    cases.push(Case::same(
        "layer_norm+modulate f32 fastwam per-frame [1,3,98,3072]",
        1e-5,
        vec![Kernel::LayerNorm, Kernel::Modulate],
        (hg.clone(), s_g, c_g),
        (hc.clone(), s_c, c_c),
        |(h, s, c)| nn::layer_norm_modulate(h, s, c, 1e-6),
    ));
    let (yg, yc) = pair(rng, (1, 3, 98, 3072), f, dev)?;
    cases.push(Case::same(
        "gated_add f32 fastwam per-frame",
        1e-6,
        vec![Kernel::GatedAdd],
        (hg.clone(), g_g, yg),
        (hc.clone(), g_c, yc),
        |(h, g, y)| nn::gated_add(h, g, y),
    ));
    let (wg, wc) = pair(rng, 3072, f, dev)?;
    let (bg, bc) = pair(rng, 3072, f, dev)?;
    let mk = |w: &Tensor, b: &Tensor, d: &Device| {
        let map = std::collections::HashMap::from([("weight".to_string(), w.clone()), ("bias".to_string(), b.clone())]);
        nn::LayerNorm::new(3072, 1e-6, VarBuilder::from_tensors(map, DType::F32, d))
    };
    let (lg, lc) = (mk(&wg, &bg, dev)?, mk(&wc, &bc, &Device::Cpu)?);
    cases.push(Case::same(
        "layer_norm affine f32 [1,294,3072]",
        1e-5,
        vec![Kernel::LayerNorm],
        (lg, hg.reshape((1, 294, 3072))?),
        (lc, hc.reshape((1, 294, 3072))?),
        |(l, h)| Module::forward(l, h),
    ));
    Ok(())
}

/// RMSNorm: per-head rows of 128 (warp path), full-width 3072 (block path).
fn rms_norm(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    let (xg, xc) = pair(rng, (1, 16, 1764, 128), BF, dev)?;
    let (wg, wc) = pair(rng, 128, DType::F32, dev)?;
    let (ng, nc) =
        (nn::RmsNorm::from_weight(wg.affine(0.1, 1.0)?, 1e-6), nn::RmsNorm::from_weight(wc.affine(0.1, 1.0)?, 1e-6));
    cases.push(Case::same(
        "rms_norm bf16 per-head [1,16,1764,128] (f32 w)",
        1e-2,
        vec![Kernel::RmsNorm],
        (ng, xg),
        (nc, xc),
        |(n, x)| Module::forward(n, x),
    ));
    let (xg, xc) = pair(rng, (1, 294, 3072), BF, dev)?;
    let (wg, wc) = pair(rng, 3072, BF, dev)?;
    let (ng, nc) = (nn::RmsNorm::from_weight(wg, 1e-6), nn::RmsNorm::from_weight(wc, 1e-6));
    cases.push(Case::same(
        "rms_norm bf16 full-width [1,294,3072] (bf16 w)",
        1e-2,
        vec![Kernel::RmsNorm],
        (ng, xg),
        (nc, xc),
        |(n, x)| Module::forward(n, x),
    ));
    Ok(())
}

/// Linear + bias (+ GELU-tanh) on the GEMM + fused bias/activation kernel (cuBLASLt off).
fn linear_bias_act(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    let (xg, xc) = pair(rng, (1, 294, 3072), BF, dev)?;
    let (wg, wc) = pair(rng, (14336, 3072), BF, dev)?;
    let (wg, wc) = (
        wg.affine(1.0 / 3072f64.sqrt(), 0.0)?,
        wc.affine(1.0 / 3072f64.sqrt(), 0.0)?.to_dtype(BF)?.to_dtype(DType::F32)?,
    );
    let (bg, bc) = pair(rng, 14336, BF, dev)?;
    for (name, act) in [
        ("linear+bias bf16 [294,3072]x[14336]", None),
        ("linear+bias+gelu_tanh bf16 [294,3072]x[14336]", Some(nn::Activation::GeluTanh)),
    ] {
        let (x, w, b) = (xg.clone(), wg.clone(), bg.clone());
        let gpu = move || without_lt(|| nn::linear_act(&x, &w, Some(&b), act));
        let (x, w, b) = (xc.clone(), wc.clone(), bc.clone());
        let cpu = move || nn::linear_act(&x, &w, Some(&b), act);
        cases.push(Case::new(name, 1.5e-2, vec![Kernel::BiasAct], gpu, cpu));
    }
    Ok(())
}

/// The flat elementwise kernels: GELU-erf without bias (Cosmos MLP), the ungated f32 + bf16
/// residual (Wan cross-attention).
fn elementwise(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    let (xg, xc) = pair(rng, (1764, 8192), BF, dev)?;
    cases.push(Case::same("act gelu_erf bf16 [1764,8192]", 1e-2, vec![Kernel::BiasAct], xg, xc, |x| {
        nn::Activation::GeluErf.forward(x)
    }));
    let (hg, hc) = pair(rng, (1, 294, 3072), DType::F32, dev)?;
    let (yg, yc) = pair(rng, (1, 294, 3072), BF, dev)?;
    cases.push(Case::same(
        "residual add f32 + bf16 [294,3072]",
        1e-5,
        vec![Kernel::GatedAdd],
        (hg, yg),
        (hc, yc),
        |(h, y)| nn::residual_add(h, y),
    ));
    Ok(())
}

/// cuBLASLt (bias / GELU-tanh epilogue, timed candidates) against GEMM + bias kernel, at the
/// DiTs' linear shapes: "candle ms" here is the GEMM + fused bias path.
fn lt_gemm(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    for (m, k, n, gelu) in [
        (294usize, 3072usize, 3072usize, false),
        (294, 3072, 14336, true),
        (294, 14336, 3072, false),
        (32, 1024, 1024, false),
        (360, 3072, 3072, false),
        (1764, 2048, 2048, false),
        (1764, 2048, 8192, true),
    ] {
        let (xg, xc) = pair(rng, (1, m, k), BF, dev)?;
        let (wg, wc) = pair(rng, (n, k), BF, dev)?;
        let s = 1.0 / (k as f64).sqrt();
        let (wg, wc) = (wg.affine(s, 0.0)?, wc.affine(s, 0.0)?.to_dtype(BF)?.to_dtype(DType::F32)?);
        let (bg, bc) = pair(rng, n, BF, dev)?;
        let act = gelu.then_some(nn::Activation::GeluTanh);
        cases.push(Case::same(
            format!("lt_gemm {}[{m},{k}]x[{n}]", if gelu { "gelu " } else { "" }),
            1.5e-2,
            vec![Kernel::LtGemm],
            (xg, wg, bg),
            (xc, wc, bc),
            move |(x, w, b)| nn::linear_act(x, w, Some(b), act),
        ));
    }
    Ok(())
}

/// The three RoPE axes (time, height, width) of a head of `d` channels.
fn rope_axes(d: usize) -> [RopeAxis; 3] {
    let h = d / 2;
    [
        RopeAxis { pairs: h - 2 * (h / 3), theta: 10000.0 },
        RopeAxis { pairs: h / 3, theta: 10000.0 },
        RopeAxis { pairs: h / 3, theta: 10000.0 },
    ]
}

/// The RoPE table of a 3-D grid for heads of 128, on the GPU and on the CPU.
fn rope_tables(grid: (usize, usize, usize), pairing: RopePairing, dev: &Device) -> Result<(RopeTable, RopeTable)> {
    Ok((
        RopeTable::grid_3d(rope_axes(128), grid, RopeFreqs::F64, pairing, dev)?,
        RopeTable::grid_3d(rope_axes(128), grid, RopeFreqs::F64, pairing, &Device::Cpu)?,
    ))
}

/// RoPE: Wan interleaved (3-D grid 3×7×14) and Cosmos halves (9×14×14).
fn rope(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    for (label, grid, pairing, heads) in [
        ("interleaved fastwam", (3usize, 7usize, 14usize), RopePairing::Interleaved, 24usize),
        ("halves cosmos", (9, 14, 14), RopePairing::Halves, 16),
    ] {
        let n = grid.0 * grid.1 * grid.2;
        let (tg, tc) = rope_tables(grid, pairing, dev)?;
        let (xg, xc) = pair(rng, (1, heads, n, 128), BF, dev)?;
        cases.push(Case::same(
            format!("rope f32-math {label} [1,{heads},{n},128]"),
            1e-2,
            vec![Kernel::Rope],
            (tg, xg),
            (tc, xc),
            |(t, x)| t.apply_f32(x),
        ));
    }
    Ok(())
}

/// The fused q/k path: RMSNorm (per head / across heads) + RoPE into a strided head view.
fn norm_rope_heads(rng: &mut SeededNoise, dev: &Device, cases: &mut Vec<Case>) -> Result<()> {
    for (label, grid, pairing, heads, per_head, wdt, with_rope) in [
        ("cosmos per-head halves", (9usize, 14usize, 14usize), RopePairing::Halves, 16usize, true, DType::F32, true),
        ("wan full-width interleaved", (3, 7, 14), RopePairing::Interleaved, 24, false, DType::BF16, true),
        ("wan full-width, no rope", (3, 7, 14), RopePairing::Interleaved, 24, false, DType::BF16, false),
        ("cosmos per-head, no rope", (9, 14, 14), RopePairing::Halves, 16, true, DType::F32, false),
    ] {
        let n = grid.0 * grid.1 * grid.2;
        let (tg, tc) = rope_tables(grid, pairing, dev)?;
        let (xg, xc) = pair(rng, (1, n, heads * 128), BF, dev)?;
        let wl = if per_head { 128 } else { heads * 128 };
        let (wg, wc) = pair(rng, wl, wdt, dev)?;
        let (ng, nc) = (nn::RmsNorm::from_weight(wg, 1e-6), nn::RmsNorm::from_weight(wc.to_dtype(wdt)?, 1e-6));
        cases.push(Case::same(
            format!("norm_rope_heads {label} [1,{n},{heads}x128]"),
            1e-2,
            if with_rope { vec![Kernel::RmsNorm, Kernel::Rope] } else { vec![Kernel::RmsNorm] },
            (xg, ng, tg),
            (xc, nc, tc),
            move |(x, norm, t)| nn::norm_rope_heads(x, heads, norm, with_rope.then_some(t)),
        ));
    }
    // the k block of a fused q/k/v output, read in place (rows 3·H·d apart), batch 2
    let grid = (3, 7, 14);
    let n = grid.0 * grid.1 * grid.2;
    let (tg, tc) = rope_tables(grid, RopePairing::Interleaved, dev)?;
    let (xg, xc) = pair(rng, (2, n, 3 * 24 * 128), BF, dev)?;
    let (wg, wc) = pair(rng, 24 * 128, BF, dev)?;
    let (ng, nc) = (nn::RmsNorm::from_weight(wg, 1e-6), nn::RmsNorm::from_weight(wc.to_dtype(BF)?, 1e-6));
    cases.push(Case::same(
        format!("norm_rope_heads wan fused q/k/v k block [2,{n},3x24x128]"),
        1e-2,
        vec![Kernel::RmsNorm, Kernel::Rope],
        (xg, ng, tg),
        (xc, nc, tc),
        |(x, norm, t)| nn::norm_rope_heads(&nn::split_qkv(x, 24)?.1, 24, norm, Some(t)),
    ));
    Ok(())
}
