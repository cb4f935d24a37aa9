//! [`verify`]: recomputes every golden row of a Cosmos Policy golden folder that this crate
//! implements (`dit.*`, `h.*`, `den.*`, `smp.*`, `inject.*`, `readout.*`) and records it in
//! the report. The recorded inputs it feeds (`dit.in.*`, `den.in.*` except the condition mask,
//! which is recomputed from the layout, and `inject.action_chunk`) are marked as inputs; so is
//! `fps`, an input of the official call that has no effect (fps modulation is off) and is not
//! an input of [`DitInput`].

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::{Golden, Kind, Report, VerifyError};
use wamachine_core::{Hidden, SplitDit, Stream};
use wamachine_solver::{Solver, SolverError};

use crate::config::Config;
use crate::denoiser::{eps_from_x0, Denoiser, DenoiserCondition, NoisyLatent};
use crate::net::{CosmosDit, DitInput, LoadError};
use crate::sampler;

/// Builds the golden model from `golden.config()` and the folder's checkpoint, runs every
/// supported computation in f32 on the CPU and checks each golden tensor.
pub fn verify(golden: &Golden, report: &mut Report) -> Result<(), VerifyError> {
    let cfg = Config::from_golden_json(golden.config()).map_err(|e| VerifyError::Config(e.to_string()))?;
    let dit = load_golden(golden.dir(), &cfg, DType::F32, &Device::Cpu)?;
    check_dit(golden, report, &dit)?;
    let denoiser = Denoiser::new(dit);
    check_denoiser(golden, report, &denoiser)?;
    check_sampler(golden, report, &denoiser)?;
    check_libero(golden, report, &cfg)
}

/// The model of a golden folder: the official-layout `checkpoint.pt` when present, else
/// `weights.safetensors` (same values), loaded strictly.
pub fn load_golden(dir: &Path, cfg: &Config, dtype: DType, device: &Device) -> Result<CosmosDit, VerifyError> {
    let official = dir.join("checkpoint.pt");
    let path = if official.exists() { official } else { dir.join("weights.safetensors") };
    CosmosDit::load(cfg, path, dtype, device).map_err(|e| match e {
        LoadError::Config(e) => VerifyError::Config(e.to_string()),
        LoadError::Checkpoint(e) => VerifyError::Checkpoint(e),
    })
}

fn solver_error(e: SolverError) -> VerifyError {
    VerifyError::Model(candle_core::Error::wrap(e))
}

/// `dit.*` and `h.*`: one B=2 forward through the layer-split contract, block by block.
fn check_dit(golden: &Golden, report: &mut Report, dit: &CosmosDit) -> Result<(), VerifyError> {
    let inputs = ["x", "timesteps", "crossattn_emb", "condition_mask", "padding_mask", "fps"];
    mark_inputs(golden, report, &inputs.map(|n| format!("dit.in.{n}")))?;
    let cond = dit.prepare(
        golden.tensor("dit.in.crossattn_emb")?,
        golden.tensor("dit.in.condition_mask")?,
        Some(golden.tensor("dit.in.padding_mask")?),
    )?;
    let input =
        DitInput { x: golden.tensor("dit.in.x")?.clone(), timesteps: golden.tensor("dit.in.timesteps")?.clone() };
    let (h, ctx) = dit.embed(&input, &cond)?;
    let single = Kind::SingleCall;
    let time = ctx.time();
    report.check(golden, "dit.temb.sinusoid", &time.sinusoid, single)?;
    report.check(golden, "dit.temb.emb", &time.emb, single)?;
    report.check(golden, "dit.temb.adaln_lora", &time.adaln_lora, single)?;
    let angles = cond.rope().angles();
    report.check(golden, "dit.rope.table", &Tensor::cat(&[angles, angles], 1)?, single)?;

    let h0 = h.get(Stream::Joint)?.clone();
    report.check(golden, "h.0", &h0, single)?;
    let (_, trace) = dit.block_traced(0, &h0, &ctx, &cond)?;
    for (name, raw) in ["self_attn", "cross_attn", "mlp"].iter().zip(dit.adaln_raw(0, &ctx)?) {
        report.check(golden, &format!("dit.block0.adaln_{name}_raw"), &raw, single)?;
    }
    report.check(golden, "dit.block0.self_attn_out", &trace.self_attn_out, single)?;
    report.check(golden, "dit.block0.cross_attn_out", &trace.cross_attn_out, single)?;
    report.check(golden, "dit.block0.mlp_out", &trace.mlp_out, single)?;

    let mut h = h;
    for l in 0..dit.num_layers() {
        h = dit.blocks(h, l..l + 1, &ctx, &cond)?;
        report.check(golden, &format!("h.{}", l + 1), h.get(Stream::Joint)?, single)?;
    }
    let h_last = h.get(Stream::Joint)?.clone();
    report.check(golden, "dit.final_layer.out", &dit.final_layer_out(&h_last, &ctx)?, single)?;
    let out = dit.output(Hidden::single(Stream::Joint, h_last), &ctx, &cond)?;
    report.check(golden, "dit.out", &out, single)?;
    Ok(())
}

fn mark_inputs(golden: &Golden, report: &mut Report, names: &[String]) -> Result<(), VerifyError> {
    for name in names {
        report.input(golden, name)?;
    }
    Ok(())
}

/// The denoiser condition of the `den.*` and `smp.*` rows: the recorded latents with the
/// recorded proprio injected into the proprio frame (where the official helper wrote it).
fn policy_condition(golden: &Golden, denoiser: &Denoiser) -> Result<DenoiserCondition, VerifyError> {
    let layout = denoiser.layout();
    let mut clean = golden.tensor("den.in.gt_frames")?.clone();
    if let Some(frame) = layout.proprio_frame {
        clean = layout.inject(&clean, frame, golden.tensor("den.in.proprio")?)?;
    }
    Ok(denoiser.prepare(golden.tensor("den.in.crossattn_emb")?, &clean, Some(golden.tensor("den.in.padding_mask")?))?)
}

/// `den.*`: one denoiser call (B=1) at the recorded σ, in split form (precondition → DiT → finish).
fn check_denoiser(golden: &Golden, report: &mut Report, denoiser: &Denoiser) -> Result<(), VerifyError> {
    let single = Kind::SingleCall;
    let inputs = ["crossattn_emb", "gt_frames", "proprio", "padding_mask", "xt", "sigma", "fps"];
    mark_inputs(golden, report, &inputs.map(|n| format!("den.in.{n}")))?;
    let cond = policy_condition(golden, denoiser)?;
    report.check(golden, "den.in.condition_mask", cond.condition_mask(), single)?;
    let noisy = NoisyLatent { x: golden.tensor("den.in.xt")?.clone(), sigma: golden.tensor("den.in.sigma")?.clone() };
    let (input, pre) = denoiser.precondition(&noisy, &cond)?;
    report.check(golden, "den.net_in", &input.x, single)?;
    report.check(golden, "den.net_timesteps", &input.timesteps, single)?;
    let f = denoiser.dit().forward(&input, cond.dit())?;
    report.check(golden, "den.net_out", &f, single)?;
    let x0 = denoiser.finish(&f, &pre, &cond)?;
    report.check(golden, "den.out.x0", &x0, single)?;
    report.check(golden, "den.out.eps", &eps_from_x0(&noisy, &x0)?, single)?;
    Ok(())
}

/// `smp.*`: the official noise, the σ schedule and the whole 5-call trajectory from the
/// recorded initial state; calls after the first are trajectory rows.
fn check_sampler(golden: &Golden, report: &mut Report, denoiser: &Denoiser) -> Result<(), VerifyError> {
    let cfg = denoiser.dit().config();
    let solver = sampler::solver(&cfg.sampler).map_err(solver_error)?;
    let n = cfg.sampler.num_stages;
    let sigmas = Tensor::new(&solver.schedule().sigmas()[..n], &Device::Cpu)?;
    report.check(golden, "smp.sigmas", &sigmas, Kind::SingleCall)?;
    let x_init = golden.tensor("smp.in.x_sigma_max")?;
    let eps = sampler::official_noise(cfg.sampler.noise_seed, x_init.shape(), &Device::Cpu)?;
    report.check(golden, "smp.in.eps", &eps, Kind::SingleCall)?;
    report.check(golden, "smp.in.x_sigma_max", &eps.affine(cfg.sampler.sigma_max, 0.0)?, Kind::SingleCall)?;

    let cond = policy_condition(golden, denoiser)?;
    let start = solver.start(x_init, 0).map_err(solver_error)?;
    let mut calls = Vec::with_capacity(n);
    let done = sampler::run(denoiser, &cond, &solver, start, |call| calls.push(call.clone())).map_err(solver_error)?;
    for call in &calls {
        let k = call.stage;
        let kind = if k == 0 { Kind::SingleCall } else { Kind::Trajectory };
        report.check(golden, &format!("smp.call{k}.sigma"), &call.input.sigma, Kind::SingleCall)?;
        report.check(golden, &format!("smp.call{k}.x_in"), &call.input.x, kind)?;
        report.check(golden, &format!("smp.call{k}.x0"), &call.x0, kind)?;
    }
    let out = solver.sample(&done).map_err(solver_error)?.to_dtype(DType::F32)?;
    report.check(golden, "smp.out", &out, Kind::Trajectory)?;
    Ok(())
}

/// `inject.*` and `readout.*`: the layout helpers on the recorded chunk and sample.
fn check_libero(golden: &Golden, report: &mut Report, cfg: &Config) -> Result<(), VerifyError> {
    let layout = &cfg.layout;
    report.input(golden, "inject.action_chunk")?;
    let chunk = golden.tensor("inject.action_chunk")?;
    let blank = Tensor::zeros(layout.latent_shape(cfg, chunk.dim(0)?), DType::F32, &Device::Cpu)?;
    let frame = layout.inject(&blank, layout.action_frame, chunk)?.narrow(2, layout.action_frame, 1)?.squeeze(2)?;
    report.check(golden, "inject.action_frame", &frame, Kind::SingleCall)?;
    let sample = golden.tensor("smp.out")?;
    report.check(golden, "readout.action_chunk", &layout.read_actions(sample)?, Kind::SingleCall)?;
    if let Some(value) = layout.read_value_raw(sample)? {
        report.check(golden, "readout.value_raw", &value, Kind::SingleCall)?;
    }
    Ok(())
}
