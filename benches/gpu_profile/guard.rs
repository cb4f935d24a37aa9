//! Accuracy guard: bf16 on the GPU against f32 on the CPU on each model's small golden config,
//! and CUDA-graph replay of the blocks against eager blocks.

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use serde_json::Value;
use wamachine_core::graphs::{BlockGraphs, GraphInput};
use wamachine_core::{Hidden, SplitDit};
use wamachine_solver::SeededNoise;

use crate::timing::rel_err;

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

pub fn guard_cosmos(dev: &Device, dir: &str) -> Result<Value> {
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
        let cond =
            dit.prepare(&t("dit.in.crossattn_emb")?, &t("dit.in.condition_mask")?, Some(&t("dit.in.padding_mask")?))?;
        let f = dit.forward(&DitInput { x: t("dit.in.x")?, timesteps: t("dit.in.timesteps")? }, &cond)?;
        let den = Denoiser::new(dit);
        let pc = den.prepare(&t("den.in.crossattn_emb")?, &t("den.in.gt_frames")?, Some(&t("den.in.padding_mask")?))?;
        let solver = sampler::solver(&cfg.sampler)?;
        let eps =
            sampler::official_noise(cfg.sampler.noise_seed, g.tensor("smp.in.x_sigma_max")?.shape().clone(), device)?;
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

pub fn guard_fastwam(dev: &Device, dir: &str) -> Result<Value> {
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
        let ctx =
            m.context(&g.tensor("in.context_text")?.to_device(device)?, &g.tensor("in.proprio")?.to_device(device)?)?;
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
    let ctx_a = m.context(&g.tensor("in.context_text")?.to_device(dev)?, &g.tensor("in.proprio")?.to_device(dev)?)?;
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

pub fn guard_motus(dev: &Device, dir: &str) -> Result<Value> {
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
        let o = m.forward(&MotusInput { video, action: t("in.action_latent")?, t_video: tt, t_action: tt }, &cond)?;
        let solver = MotusSolver::new(FlowConfig::motus(), &cond)?;
        let end =
            solver.run(&m, &cond, solver.start(&t("infer.noise_video")?, &t("infer.noise_action")?, 0)?, |_, _| {})?;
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
