//! Denoiser/solver glue (spec §7 step 6): plain flow Euler on `t = linspace(1, 0, N+1)`, no
//! shift, no guidance, both branches on the same stage, video frame 0 reset to the observation
//! latent after every update.

use candle_core::{Result, Tensor};
use wamachine_core::SplitDit;
use wamachine_solver::{FlowConfig, FlowEuler, PostStep, Solver, SolverError, SolverState};

use crate::condition::Condition;
use crate::model::{Motus, MotusInput, MotusOutput};

/// The frame-0 reset of the video branch: `x_v[:, :, 0..F0] ← c0`, the solver's post-step hook.
#[derive(Clone, Debug)]
pub struct Frame0Reset {
    cond_latent: Tensor,
}

impl Frame0Reset {
    /// Resets to the observation latent `c0` `[B, C, F0, H, W]`.
    pub fn new(cond_latent: Tensor) -> Self {
        Self { cond_latent }
    }
}

impl PostStep for Frame0Reset {
    fn apply(&self, latent: Tensor, _stage: usize) -> Result<Tensor> {
        let f0 = self.cond_latent.dim(2)?;
        let rest = latent.dim(2)? - f0;
        Tensor::cat(&[&self.cond_latent.to_dtype(latent.dtype())?, &latent.narrow(2, f0, rest)?], 2)
    }
}

/// The solver states of both branches, always on the same stage.
#[derive(Clone, Debug)]
pub struct JointState {
    pub video: SolverState,
    pub action: SolverState,
}

impl JointState {
    pub fn stage(&self) -> usize {
        self.video.stage()
    }
}

/// The two flow-Euler solvers of one replan: video (with the frame-0 reset of the replan's
/// condition) and action.
#[derive(Clone, Debug)]
pub struct MotusSolver {
    video: FlowEuler,
    action: FlowEuler,
}

impl MotusSolver {
    /// `flow` is [`FlowConfig::motus`] (optionally with the bf16 schedule); the reset uses
    /// `cond`'s observation latent.
    pub fn new(flow: FlowConfig, cond: &Condition) -> std::result::Result<Self, SolverError> {
        Ok(Self {
            video: FlowEuler::new(flow)?.with_post_step(Frame0Reset::new(cond.cond_latent().clone())),
            action: FlowEuler::new(flow)?,
        })
    }

    pub fn video(&self) -> &FlowEuler {
        &self.video
    }

    pub fn action(&self) -> &FlowEuler {
        &self.action
    }

    /// Both branches entering `stage` from the given latents (fresh noise or remapped); the video
    /// latent gets its frame 0 reset.
    pub fn start(&self, video: &Tensor, action: &Tensor, stage: usize) -> std::result::Result<JointState, SolverError> {
        Ok(JointState { video: self.video.start(video, stage)?, action: self.action.start(action, stage)? })
    }

    /// The network input of the state's stage: both latents and `t_scaled = 1000·t_k` for both.
    pub fn input(&self, state: &JointState) -> std::result::Result<MotusInput, SolverError> {
        let t = self.video.schedule().time_input(state.video.stage())?;
        let t_action = self.action.schedule().time_input(state.action.stage())?;
        Ok(MotusInput {
            video: self.video.model_input(&state.video)?,
            action: self.action.model_input(&state.action)?,
            t_video: t,
            t_action,
        })
    }

    /// One Euler step of both branches with the velocities of the state's stage.
    pub fn step(&self, state: &JointState, out: &MotusOutput) -> std::result::Result<JointState, SolverError> {
        Ok(JointState {
            video: self.video.step(&state.video, &out.video)?,
            action: self.action.step(&state.action, &out.action)?,
        })
    }

    pub fn is_done(&self, state: &JointState) -> bool {
        self.video.is_done(&state.video) && self.action.is_done(&state.action)
    }

    /// Runs `model` from `state` to the end, calling `on_step(state, output)` after every network
    /// call (before the update); returns the finished state.
    pub fn run(
        &self,
        model: &Motus,
        cond: &Condition,
        mut state: JointState,
        mut on_step: impl FnMut(&JointState, &MotusOutput),
    ) -> std::result::Result<JointState, SolverError> {
        while !self.is_done(&state) {
            let out = model.forward(&self.input(&state)?, cond)?;
            on_step(&state, &out);
            state = self.step(&state, &out)?;
        }
        Ok(state)
    }

    /// The final video latent and action chunk of a finished state.
    pub fn sample(&self, state: &JointState) -> std::result::Result<(Tensor, Tensor), SolverError> {
        Ok((self.video.sample(&state.video)?, self.action.sample(&state.action)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn frame0_reset_overwrites_only_frame_0() {
        let c0 = Tensor::full(7f32, (1, 2, 1, 2, 2), &Device::Cpu).unwrap();
        let x = Tensor::arange(0f32, 24., &Device::Cpu).unwrap().reshape((1, 2, 3, 2, 2)).unwrap();
        let hook = Frame0Reset::new(c0);
        let y = hook.apply(x.clone(), 1).unwrap();
        for c in 0..2 {
            for f in 0..3 {
                let got =
                    y.get(0).unwrap().get(c).unwrap().get(f).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let want = if f == 0 {
                    vec![7.0; 4]
                } else {
                    x.get(0).unwrap().get(c).unwrap().get(f).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
                };
                assert_eq!(got, want, "channel {c} frame {f}");
            }
        }
        // a projection: applying it twice changes nothing
        assert_eq!(
            hook.apply(y.clone(), 2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
    }
}
