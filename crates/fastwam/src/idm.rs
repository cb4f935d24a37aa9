//! IDM inference with the solver crate (spec §5, §6.4 steps 2–5): shifted flow-matching Euler,
//! one instance per branch, the video branch resetting latent frame 0 after every update; then
//! the t = 0 prefill and the action steps over its cache.

use candle_core::Tensor;
use wamachine_core::SplitDit;
use wamachine_solver::{FlowConfig, FlowEuler, PostStep, Result, SchedulePrecision, Solver, SolverState};

use crate::cache::PrefillCache;
use crate::config::Config;
use crate::model::{FastWam, StepInput};

/// The video branch's post-step hook: latent frame 0 `[B, C, 1, H, W]` is overwritten with the
/// clean observation latent (its prediction is discarded, spec §5). A projection.
#[derive(Clone, Debug)]
pub struct FirstFrameReset {
    first_frame: Tensor,
}

impl FirstFrameReset {
    pub fn new(first_frame: Tensor) -> Self {
        Self { first_frame }
    }
}

impl PostStep for FirstFrameReset {
    fn apply(&self, latent: Tensor, _stage: usize) -> candle_core::Result<Tensor> {
        let frames = latent.dim(2)?;
        let first = self.first_frame.to_dtype(latent.dtype())?;
        if frames == 1 {
            return Ok(first);
        }
        Tensor::cat(&[&first, &latent.narrow(2, 1, frames - 1)?], 2)
    }
}

/// The flow schedule of the video branch (shift `sampler.video_shift`).
pub fn video_flow(cfg: &Config, precision: SchedulePrecision) -> FlowConfig {
    FlowConfig { num_steps: cfg.sampler.num_inference_steps, shift: cfg.sampler.video_shift, precision }
}

/// The flow schedule of the action branch (shift `sampler.action_shift`).
pub fn action_flow(cfg: &Config, precision: SchedulePrecision) -> FlowConfig {
    FlowConfig { num_steps: cfg.sampler.num_inference_steps, shift: cfg.sampler.action_shift, precision }
}

/// The video solver of a replan, resetting frame 0 to `first_frame`.
pub fn video_solver(cfg: &Config, first_frame: &Tensor, precision: SchedulePrecision) -> Result<FlowEuler> {
    Ok(FlowEuler::new(video_flow(cfg, precision))?.with_post_step(FirstFrameReset::new(first_frame.clone())))
}

/// The action solver.
pub fn action_solver(cfg: &Config, precision: SchedulePrecision) -> Result<FlowEuler> {
    FlowEuler::new(action_flow(cfg, precision))
}

/// Runs `model` from `state` to the end of `solver`'s schedule, one forward per stage at
/// `t_k = time_input(k)`; `on_step(k, x_k, v̂_k)` sees every model call.
pub fn denoise<M>(
    model: &M,
    cond: &M::Condition,
    solver: &FlowEuler,
    mut state: SolverState,
    mut on_step: impl FnMut(usize, &Tensor, &Tensor),
) -> Result<SolverState>
where
    M: SplitDit<Input = StepInput, Output = Tensor>,
{
    while !solver.is_done(&state) {
        let k = state.stage();
        let input = StepInput { latent: solver.model_input(&state)?, t: solver.schedule().time_input(k)? };
        let v = model.forward(&input, cond)?;
        on_step(k, &input.latent, &v);
        state = solver.step(&state, &v)?;
    }
    Ok(state)
}

/// The result of one replan: the final video latent, its prefill cache and the action chunk
/// (normalised units, `[B, S_a, action_dim]`).
#[derive(Clone, Debug)]
pub struct Replan {
    pub video: Tensor,
    pub prefill: PrefillCache,
    pub actions: Tensor,
}

/// One IDM replan from given noise (spec §6.4 steps 2–5): `context` from
/// [`FastWam::context`], `first_frame [B, C, 1, H, W]`, `video_noise [B, C, T, H, W]` (frame 0
/// is replaced), `action_noise [B, S_a, action_dim]`. 10 video steps + 1 prefill + 10 action
/// steps for the LIBERO sampler; latents and Euler updates in f32.
pub fn replan(
    model: &FastWam,
    context: &Tensor,
    first_frame: &Tensor,
    video_noise: &Tensor,
    action_noise: &Tensor,
    precision: SchedulePrecision,
) -> Result<Replan> {
    let cfg = model.config();
    let (_, _, t, h, w) = video_noise.dims5()?;
    let video_cond = model.video_condition(context, (t, h, w))?;
    let solver = video_solver(cfg, first_frame, precision)?;
    let state = solver.start(&video_noise.to_dtype(candle_core::DType::F32)?, 0)?;
    let video = solver.sample(&denoise(model.video(), &video_cond, &solver, state, |_, _, _| ())?)?;
    let prefill = model.prefill(&video, &video_cond)?;
    let action_cond = model.action_condition(context, prefill.clone())?;
    let solver = action_solver(cfg, precision)?;
    let state = solver.start(&action_noise.to_dtype(candle_core::DType::F32)?, 0)?;
    let actions = solver.sample(&denoise(model.action(), &action_cond, &solver, state, |_, _, _| ())?)?;
    Ok(Replan { video, prefill, actions })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn reset_replaces_only_frame_zero() {
        let d = &Device::Cpu;
        let first = Tensor::full(7f32, (1, 2, 1, 2, 2), d).unwrap();
        let x = Tensor::arange(0f32, 24., d).unwrap().reshape((1, 2, 3, 2, 2)).unwrap();
        let hook = FirstFrameReset::new(first.to_dtype(DType::F64).unwrap());
        let y = hook.apply(x.clone(), 3).unwrap();
        assert_eq!(y.dtype(), DType::F32);
        assert_eq!(y.narrow(2, 0, 1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![7.0; 8]);
        let rest = |t: &Tensor| t.narrow(2, 1, 2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(rest(&y), rest(&x));
        // a projection
        let yy = hook.apply(y.clone(), 4).unwrap();
        assert_eq!(
            yy.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
    }

    #[test]
    fn libero_schedule_sigmas() {
        // spec §5 table: σ_4 = 0.882353, σ_5 = 0.833333, t_9 = 357.1429
        let s = FlowEuler::new(video_flow(&Config::libero(), SchedulePrecision::F32)).unwrap();
        assert!((s.schedule().sigma(4).unwrap() - 0.882353).abs() < 1e-6);
        assert!((s.schedule().sigma(5).unwrap() - 0.833333).abs() < 1e-6);
        assert!((s.schedule().time_input(9).unwrap() - 357.1429).abs() < 1e-3);
        let b = FlowEuler::new(action_flow(&Config::libero(), SchedulePrecision::Bf16Inputs)).unwrap();
        assert_eq!(b.schedule().time_input(4).unwrap(), 884.0);
        assert_eq!(b.step_sizes()[9], -0.357421875);
    }
}
