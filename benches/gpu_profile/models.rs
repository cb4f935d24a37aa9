//! Model profiles: each model at full size with seeded random bf16 weights on the GPU, its
//! native replan, forwards and block stacks timed by one shared procedure ([`run_workload`]).

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor};
use serde_json::{json, Value};
use wamachine_core::cuda::{self, GraphStep};
use wamachine_core::nn::fused::{self, Kernel};
use wamachine_core::{Hidden, SplitDit};
use wamachine_solver::SeededNoise;

use crate::opts::Opts;
use crate::timing::{device_bound, gpu_ms, median, min, ops_json, ops_line, rel_err, weights_in_use, GIB};
use crate::weights::device_vb;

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
    let med = replan_fused(dev, opts, &w, &mut out)?;
    if opts.baseline_reps > 0 {
        replan_candle(dev, opts, &*w.replan, med, &mut out)?;
    }
    // the same with candle's small-upload cache on (no pageable H2D copy, hence no stream
    // drain, per broadcast/strided op); kept on for everything below
    let _cache = cuda::param_cache(dev)?;
    let cmed = replan_cached(dev, opts, &*w.replan, &mut out)?;
    ablation(dev, &*w.replan, cmed, &mut out)?;
    forwards(dev, &w.forwards, &mut out)?;
    blocks(dev, w.blocks, &mut out)?;
    Ok(out)
}

/// Median host wall ms (with a synchronize) of 3 calls of `replan`.
fn replan_walls(dev: &Device, replan: &dyn Fn() -> Result<()>) -> Result<f64> {
    let mut walls = Vec::new();
    for _ in 0..3 {
        let t = Instant::now();
        replan()?;
        dev.synchronize()?;
        walls.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(&walls))
}

/// The native replan with the fused kernels on, after two warm-up calls (JIT of every kernel
/// module, cuBLAS heuristics, pool growth), and the pool's peak memory over the timed calls:
/// `out["replan"]`, `out["memory"]`. Returns the median GPU ms.
fn replan_fused(dev: &Device, opts: &Opts, w: &Workload, out: &mut Value) -> Result<f64> {
    let (floor, target, eager_ref, compile_ref) = w.refs;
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
    let wall = replan_walls(dev, &*w.replan)?;
    println!(
        "native replan (fused): {med:.2} ms GPU (median of {}, min {:.2}; wall+sync {:.2} ms; first call {first:.0} ms) | floor {floor} | target {target} | official eager {eager_ref} / compile {compile_ref}",
        opts.reps,
        min(&all),
        wall
    );
    println!(
        "memory: weights+condition {:.2} GiB in use before the replan, replan peak {:.2} GiB (pool high-water), device used {:.2} GiB",
        base.used_bytes as f64 / GIB,
        peak.peak_used_bytes as f64 / GIB,
        peak.device_used_bytes as f64 / GIB
    );
    out["replan"] = json!({ "gpu_ms_median": med, "gpu_ms_min": min(&all), "gpu_ms_all": all, "wall_sync_ms": wall,
                            "first_call_ms": first, "reps": opts.reps, "warmup": 2 });
    out["memory"] = json!({ "in_use_before_gib": base.used_bytes as f64 / GIB, "peak_used_gib": peak.peak_used_bytes as f64 / GIB,
                            "peak_reserved_gib": peak.peak_reserved_bytes as f64 / GIB, "device_used_gib": peak.device_used_bytes as f64 / GIB,
                            "method": "default memory pool USED_MEM_HIGH (cuMemAllocAsync), reset after warm-up" });
    Ok(med)
}

/// The candle baseline: the replan with every fused kernel off, against `med` (fused):
/// `out["replan_candle"]`.
fn replan_candle(dev: &Device, opts: &Opts, replan: &dyn Fn() -> Result<()>, med: f64, out: &mut Value) -> Result<()> {
    fused::set_all(false);
    let r = gpu_ms(dev, 1, opts.baseline_reps, replan);
    fused::set_all(true);
    let (bmed, ball) = r?;
    println!(
        "native replan, fused kernels off (candle ops): {bmed:.2} ms GPU (median of {}) -> kernels buy {:.2}x",
        opts.baseline_reps,
        bmed / med
    );
    out["replan_candle"] = json!({ "gpu_ms_median": bmed, "gpu_ms_all": ball });
    Ok(())
}

/// The replan with the small-upload cache on (the caller holds it): `out["replan_param_cache"]`.
/// Returns the median GPU ms.
fn replan_cached(dev: &Device, opts: &Opts, replan: &dyn Fn() -> Result<()>, out: &mut Value) -> Result<f64> {
    replan()?;
    let (cmed, call) = gpu_ms(dev, 1, opts.reps, replan)?;
    let wall = replan_walls(dev, replan)?;
    println!(
        "native replan (fused + small-upload cache): {cmed:.2} ms GPU (median of {}, min {:.2}; wall+sync {:.2} ms)",
        opts.reps,
        min(&call),
        wall
    );
    out["replan_param_cache"] = json!({ "gpu_ms_median": cmed, "gpu_ms_min": min(&call), "gpu_ms_all": call,
                                        "wall_sync_ms": wall });
    Ok(cmed)
}

/// What each kernel family buys in context: the replan with that family alone switched off,
/// against `cmed` (everything on): `out["ablation"]`.
fn ablation(dev: &Device, replan: &dyn Fn() -> Result<()>, cmed: f64, out: &mut Value) -> Result<()> {
    let mut abl = serde_json::Map::new();
    let mut parts = Vec::new();
    for k in Kernel::ALL {
        if !fused::is_enabled(k) {
            continue;
        }
        fused::set_enabled(k, false);
        let r = gpu_ms(dev, 1, 2, replan);
        fused::set_enabled(k, true);
        let (kmed, _) = r?;
        parts.push(format!("{} +{:.1}", k.name(), kmed - cmed));
        abl.insert(k.name().into(), json!({ "replan_ms_without": kmed, "saves_ms": kmed - cmed }));
    }
    println!("  replan ms added by switching one kernel family off: {}", parts.join(", "));
    out["ablation"] = Value::Object(abl);
    Ok(())
}

/// Per forward: eager GPU time, device-bound time (spin-prefilled), host enqueue, op breakdown,
/// and their sums over a replan: `out["forwards"]`, `out["forwards_sum"]`.
fn forwards(dev: &Device, steps: &[(&'static str, usize, Step<'_>)], out: &mut Value) -> Result<()> {
    let mut fwd = serde_json::Map::new();
    let mut sum_eager = 0.0;
    let mut sum_dev = 0.0;
    for (label, calls, f) in steps {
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
    Ok(())
}

/// Per block stack: one block (breakdown) and the whole stack eager and as a CUDA graph, the
/// replay checked against the eager stack: `out["blocks"]`.
fn blocks(dev: &Device, stacks: Vec<(&'static str, Step<'_>, GraphBody<'_>)>, out: &mut Value) -> Result<()> {
    let mut blk = serde_json::Map::new();
    for (label, one, mut stack) in stacks {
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
    Ok(())
}

/// One line of the summary: the model's replan times, the forwards' sum, its references and
/// peak memory.
pub fn summary_line(model: &str, v: &Value) -> String {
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

pub fn profile_cosmos(dev: &Device, opts: &Opts) -> Result<Value> {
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

pub fn profile_fastwam(dev: &Device, opts: &Opts) -> Result<Value> {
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
    let vnoise = rng.standard_normal((1, cfg.video.in_dim, s.latent_frames, s.latent_height, s.latent_width), dev)?;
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

pub fn profile_motus(dev: &Device, opts: &Opts) -> Result<Value> {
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
