//! `wamachine verify --model fastwam`: every golden tensor this crate computes, checked against
//! the official code's recording (tests/golden/fastwam/README.md).
//!
//! Single calls (the video step, the prefill, the action step and their intermediates) run on
//! the golden's own inputs; the full 10 + 1 + 10 inference runs from the stored noise through
//! the solver crate and is checked at the trajectory tolerance. Pure inputs (`in.context_text`,
//! `in.proprio`, `in.first_frame_latent`, the two input masks, the noise and its seed) are not
//! computations and stay not-supported.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::{Golden, Kind, Report, VerifyError};
use wamachine_core::{SplitDit, Stream};
use wamachine_solver::{FlowEuler, PostStep, SchedulePrecision, Solver};

use crate::config::Config;
use crate::idm::{action_solver, denoise, video_flow, FirstFrameReset};
use crate::mask::{action_mask, video_mask};
use crate::model::{FastWam, StepInput};

/// Verifies on the CPU in f32 (the tolerances of CONVENTIONS.md).
pub fn verify(golden: &Golden, report: &mut Report) -> Result<(), VerifyError> {
    verify_on(golden, report, &Device::Cpu, DType::F32)
}

/// Verifies with the model on `device` in compute dtype `dtype`.
pub fn verify_on(golden: &Golden, report: &mut Report, device: &Device, dtype: DType) -> Result<(), VerifyError> {
    let cfg = Config::from_golden_json(golden.config()).map_err(|e| VerifyError::Config(e.to_string()))?;
    let model = FastWam::load(&cfg, checkpoint_file(golden), dtype, device)?;
    Checker { golden, report, device }.run(&model)
}

/// The official-layout `checkpoint.pt` when present, else `weights.safetensors`.
pub fn checkpoint_file(golden: &Golden) -> PathBuf {
    let pt = golden.dir().join("checkpoint.pt");
    if pt.exists() {
        pt
    } else {
        golden.dir().join("weights.safetensors")
    }
}

/// Records the latents the video solver's post-step hook receives (`x_in + Δ·v̂`, before the
/// frame-0 reset) and applies the reset.
struct Recording {
    reset: FirstFrameReset,
    seen: Arc<Mutex<Vec<Tensor>>>,
}

impl PostStep for Recording {
    fn apply(&self, latent: Tensor, stage: usize) -> candle_core::Result<Tensor> {
        self.seen.lock().map_err(|_| candle_core::Error::Msg("poisoned recorder".into()))?.push(latent.clone());
        self.reset.apply(latent, stage)
    }
}

struct Checker<'a> {
    golden: &'a Golden,
    report: &'a mut Report,
    device: &'a Device,
}

impl Checker<'_> {
    /// A recorded input, marked as such in the report.
    fn input(&mut self, name: &str) -> Result<Tensor, VerifyError> {
        self.report.input(self.golden, name)?;
        Ok(self.golden.tensor(name)?.to_device(self.device)?)
    }

    fn scalar(&self, name: &str) -> Result<f64, VerifyError> {
        Ok(self.golden.tensor(name)?.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?[0])
    }

    /// The schedule index of the recorded single step of `branch` (`derived.<branch>_step_index`).
    fn step_index(&self, branch: &str) -> Result<usize, VerifyError> {
        let key = format!("{branch}_step_index");
        let value = self.golden.config()["derived"][&key].as_u64();
        value
            .map(|v| v as usize)
            .ok_or_else(|| VerifyError::Config(format!("`derived.{key}` missing or not an integer")))
    }

    fn check(&mut self, name: &str, actual: &Tensor, kind: Kind) -> Result<(), VerifyError> {
        let actual = actual.to_dtype(DType::F32)?;
        Ok(self.report.check(self.golden, name, &actual, kind)?)
    }

    fn run(&mut self, model: &FastWam) -> Result<(), VerifyError> {
        let single = Kind::SingleCall;
        let context = model.context(&self.input("in.context_text")?, &self.input("in.proprio")?)?;
        self.check("in.context", &context, single)?;
        // The model attends to every context row (spec §10: the masks are all-true in practice);
        // a golden with a real context mask would need masked cross-attention.
        for mask in ["in.context_mask", "in.context_text_mask"] {
            if self.input(mask)?.to_dtype(DType::F32)?.flatten_all()?.min(0)?.to_scalar::<f32>()? < 1.0 {
                self.report.fail(mask, "masked context rows are not supported");
            }
        }
        self.input("infer.noise_seed")?;

        // one video step (schedule index 4)
        let x = self.input("video.x")?;
        let (_, _, t, h, w) = x.dims5()?;
        let vcond = model.video_condition(&context, (t, h, w))?;
        self.check("video.context_emb", vcond.context_embedding(), single)?;
        self.check("video.rope_cos", vcond.rope().cos(), single)?;
        self.check("video.rope_sin", vcond.rope().sin(), single)?;
        self.check(
            "video.self_attn_mask",
            &video_mask(vcond.tokens(), vcond.tokens_per_frame(), self.device)?,
            single,
        )?;
        let video = model.video();
        let input = StepInput { latent: x, t: self.scalar("video.timestep")? };
        let (mut hid, step) = video.embed(&input, &vcond)?;
        self.check("video.token_timesteps", &step.token_timesteps(self.device)?, single)?;
        self.check("video.t", &step.token_time_embedding()?, single)?;
        self.check("video.t_mod", &step.token_modulation()?, single)?;
        self.check("video.h.0", hid.get(Stream::Video)?, single)?;
        for l in 0..video.num_layers() {
            hid = video.blocks(hid, l..l + 1, &step, &vcond)?;
            self.check(&format!("video.h.{}", l + 1), hid.get(Stream::Video)?, single)?;
        }
        self.check("video.head_out", &video.head_tokens(&hid, &step)?, single)?;
        self.check("video.pred", &video.output(hid, &step, &vcond)?, single)?;

        // the prefill on the final video latent: hidden states layer by layer, then the cache
        // through the runtime path
        let px = self.input("prefill.x")?;
        let (mut hid, pstep) = video.embed(&StepInput { latent: px.clone(), t: 0.0 }, &vcond)?;
        self.check("prefill.t_mod", &pstep.token_modulation()?, single)?;
        self.check("prefill.h.0", hid.get(Stream::Video)?, single)?;
        for l in 0..video.num_layers() {
            hid = video.blocks(hid, l..l + 1, &pstep, &vcond)?;
            self.check(&format!("prefill.h.{}", l + 1), hid.get(Stream::Video)?, single)?;
        }
        let cache = model.prefill(&px, &vcond)?;
        for l in 0..cache.num_layers() {
            self.check(&format!("prefill.k.{l}"), &cache.merged_keys(l)?, single)?;
            self.check(&format!("prefill.v.{l}"), &cache.merged_values(l)?, single)?;
        }

        // one action step (schedule index 5) over that cache
        let acond = model.action_condition(&context, cache)?;
        self.check("action.context_emb", acond.context_embedding(), single)?;
        self.check("action.rope_cos", acond.rope().cos(), single)?;
        self.check("action.rope_sin", acond.rope().sin(), single)?;
        self.check("action.attn_mask", &action_mask(acond.prefill().tokens()?, acond.horizon(), self.device)?, single)?;
        let action = model.action();
        let input = StepInput { latent: self.input("action.x")?, t: self.scalar("action.timestep")? };
        let (mut hid, astep) = action.embed(&input, &acond)?;
        self.check("action.t", astep.time_embedding(), single)?;
        self.check("action.t_mod", astep.modulation(), single)?;
        self.check("action.h.0", hid.get(Stream::Action)?, single)?;
        for l in 0..action.num_layers() {
            hid = action.blocks(hid, l..l + 1, &astep, &acond)?;
            self.check(&format!("action.h.{}", l + 1), hid.get(Stream::Action)?, single)?;
        }
        self.check("action.pred", &action.output(hid, &astep, &acond)?, single)?;

        self.inference(model, &context)
    }

    /// The full 10 + 1 + 10 inference from the stored noise (`infer.*`), as [`crate::idm::replan`]
    /// runs it, with every model call and update recorded; the single steps' inputs and
    /// timesteps (`video.x`, `action.x`, `prefill.x`, `*.timestep`) are states of it.
    fn inference(&mut self, model: &FastWam, context: &Tensor) -> Result<(), VerifyError> {
        let (single, traj) = (Kind::SingleCall, Kind::Trajectory);
        let (vstage, astage) = (self.step_index("video")?, self.step_index("action")?);
        let cfg = model.config();
        let seen = Arc::new(Mutex::new(Vec::new()));
        let hook = Recording { reset: FirstFrameReset::new(self.input("in.first_frame_latent")?), seen: seen.clone() };
        let vsolver =
            FlowEuler::new(video_flow(cfg, SchedulePrecision::F32)).map_err(model_error)?.with_post_step(hook);
        let asolver = action_solver(cfg, SchedulePrecision::F32).map_err(model_error)?;
        for (branch, solver) in [("video", &vsolver), ("action", &asolver)] {
            let n = solver.schedule().num_stages();
            let ts: Vec<f32> = solver.schedule().time_inputs().iter().map(|&t| t as f32).collect();
            let ds: Vec<f32> = solver.step_sizes().iter().map(|&d| d as f32).collect();
            self.check(&format!("infer.sched.{branch}.timesteps"), &Tensor::from_vec(ts, n, self.device)?, single)?;
            self.check(&format!("infer.sched.{branch}.deltas"), &Tensor::from_vec(ds, n, self.device)?, single)?;
        }
        let video = model.video();
        let noise = self.input("infer.noise_video")?;
        let (_, _, t, h, w) = noise.dims5()?;
        let vcond = model.video_condition(context, (t, h, w))?;
        let mut calls = Vec::new();
        let state = vsolver.start(&noise, 0).map_err(model_error)?;
        let done = denoise(video, &vcond, &vsolver, state, |k, x, v| calls.push((k, x.clone(), v.clone())))
            .map_err(model_error)?;
        let final_video = vsolver.sample(&done).map_err(model_error)?;
        // the hook saw the entry latent (stage 0), then x_out of every step
        let outs = seen.lock().map_err(|_| candle_core::Error::Msg("poisoned recorder".into()))?.split_off(1);
        for ((k, x, v), out) in calls.iter().zip(&outs) {
            self.check(&format!("infer.video.x_in.{k}"), x, traj)?;
            self.check(&format!("infer.video.pred.{k}"), v, traj)?;
            self.check(&format!("infer.video.x_out.{k}"), out, traj)?;
        }
        self.check("infer.video.final", &final_video, traj)?;
        self.check("prefill.x", &final_video, traj)?;
        if let Some((_, x, _)) = calls.iter().find(|(k, _, _)| *k == vstage) {
            self.check("video.x", x, traj)?;
        }
        self.check(
            "video.timestep",
            &Tensor::new(&[vsolver.schedule().time_input(vstage).map_err(model_error)? as f32], self.device)?,
            single,
        )?;

        let cache = model.prefill(&final_video, &vcond)?;
        let acond = model.action_condition(context, cache)?;
        let mut calls = Vec::new();
        let state = asolver.start(&self.input("infer.noise_action")?, 0).map_err(model_error)?;
        let done = denoise(model.action(), &acond, &asolver, state, |k, x, v| calls.push((k, x.clone(), v.clone())))
            .map_err(model_error)?;
        let actions = asolver.sample(&done).map_err(model_error)?;
        // without a hook, x_out of step k is the latent entering step k + 1 (or the sample)
        let outs: Vec<&Tensor> = calls.iter().skip(1).map(|(_, x, _)| x).chain([&actions]).collect();
        for ((k, x, v), out) in calls.iter().zip(outs) {
            self.check(&format!("infer.action.x_in.{k}"), x, traj)?;
            self.check(&format!("infer.action.pred.{k}"), v, traj)?;
            self.check(&format!("infer.action.x_out.{k}"), out, traj)?;
        }
        if let Some((_, x, _)) = calls.iter().find(|(k, _, _)| *k == astage) {
            self.check("action.x", x, traj)?;
        }
        self.check(
            "action.timestep",
            &Tensor::new(&[asolver.schedule().time_input(astage).map_err(model_error)? as f32], self.device)?,
            single,
        )?;
        self.check("infer.action.final", &actions.squeeze(0)?, traj)?;
        Ok(())
    }
}

fn model_error(e: wamachine_solver::SolverError) -> VerifyError {
    match e {
        wamachine_solver::SolverError::Candle(e) => VerifyError::Model(e),
        other => VerifyError::Model(candle_core::Error::wrap(other)),
    }
}
