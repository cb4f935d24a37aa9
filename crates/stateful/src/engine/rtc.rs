//! RTC on the engine ([`crate::baselines::rtc`]): the reference of a replan from the previous
//! chunk, the guided step (the forward with the action track's input tracked, then the
//! vector–Jacobian product outside the DiT clock), and the actions executed this cycle.

use std::time::Instant;

use candle_core::{DType, Tensor, Var};

use super::paths::BranchRun;
use super::step::Forward;
use super::{ActionChunk, Ctx, Engine, Step, Tally};
use crate::baselines::rtc::{
    executed_rows, guidance_direction, guidance_weight, prefix_weights, reference, RtcProfile,
};
use crate::baselines::Method;
use crate::error::{During, EngineError, ModelResult, Result};
use crate::model::{StepInput, WamModel};

/// What guides the chunk of one replan: the action track, `Y` `[H, D]` and the prefix
/// weights `[H, 1]`, in model units.
#[derive(Clone, Debug)]
pub(super) struct RtcReference {
    branch: usize,
    track: usize,
    target: Tensor,
    weights: Tensor,
}

impl<M: WamModel> Engine<M> {
    fn rtc_profile(&self) -> Result<RtcProfile> {
        self.profile.baselines.rtc.clone().ok_or_else(|| EngineError::Usage("rtc: no [profile.baselines.rtc]".into()))
    }

    /// The reference of the coming replan: the previous chunk advanced by the executed `s`
    /// actions, weighted by the prefix schedule (`None` on the first replan and in other modes).
    pub(super) fn rtc_reference(&self) -> Result<Option<RtcReference>> {
        if self.profile.method != Method::Rtc {
            return Ok(None);
        }
        let Some(last) = &self.last else { return Ok(None) };
        let rtc = self.rtc_profile()?;
        let (branch, track) = self.model.action_track().ok_or_else(|| EngineError::Mismatch {
            model: self.model.spec().id.clone(),
            reason: "rtc needs the model's action track".into(),
        })?;
        let previous = last.samples[branch].tracks[track].to_dtype(DType::F32).during("previous chunk")?;
        let rows = self.model.action_rows(&previous).map_err(|e| self.model_err("action rows", e))?;
        let horizon = rows.dim(0).during("previous chunk")?;
        let target = reference(&rows, rtc.execute).during("RTC reference")?;
        let w = prefix_weights(rtc.delay, horizon.saturating_sub(rtc.execute), horizon, rtc.schedule);
        let w: Vec<f32> = w.into_iter().map(|v| v as f32).collect();
        let weights = Tensor::from_vec(w, (horizon, 1), rows.device()).during("prefix weights")?;
        Ok(Some(RtcReference { branch, track, target, weights }))
    }

    /// Whether this step is guided: RTC, a reference, the action track's branch, not the
    /// untimed native reference.
    pub(super) fn rtc_guides(&self, run: &BranchRun, ctx: Ctx) -> bool {
        !ctx.reference && self.rtc.as_ref().is_some_and(|r| r.branch == run.branch)
    }

    /// The step's forward with the action track's input tracked, then the guidance
    /// `x̂0 ← x̂0 + σ·w·(∂a/∂x)ᵀ W ⊙ (Y − a)` on its output (the VJP timed apart from the DiT).
    pub(super) fn guided_forward(
        &mut self,
        run: &mut BranchRun,
        input: &StepInput,
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Forward> {
        let r = self.rtc.clone().ok_or_else(|| EngineError::Usage("rtc: a guided step without a reference".into()))?;
        let beta = self.rtc_profile()?.max_guidance;
        let k = r.track;
        let x = Var::from_tensor(&input.tracks[k].latent).during("tracked input")?;
        let mut tracked = input.clone();
        tracked.tracks[k].latent = x.as_tensor().clone();
        let mut forward = self.forward(run, &tracked, cond, ctx, tally)?;
        let started = Instant::now();
        let sigma = input.tracks[k].sigma;
        let prediction = run.solvers[k].prediction();
        let guided = (|| -> ModelResult<Tensor> {
            let x0 = prediction.denoised(x.as_tensor(), &forward.outputs[k], sigma)?;
            let a = self.model.action_rows(&x0.to_dtype(DType::F32)?)?;
            let g = guidance_direction(&x, &a, &r.target, &r.weights)?;
            let w = guidance_weight(prediction.clean_fraction(sigma), beta);
            let x0 = (x0.detach() + g.to_dtype(x0.dtype())?.affine(sigma * w, 0.0)?)?;
            Ok(prediction.output_for(&x.as_tensor().detach(), &x0, sigma)?)
        })()
        .map_err(|e| self.model_err("RTC guidance", e))?;
        self.model.spec().device.synchronize().during("RTC guidance")?;
        tally.vjp_ms += started.elapsed().as_secs_f64() * 1e3;
        for (j, out) in forward.outputs.iter_mut().enumerate() {
            *out = if j == k { guided.to_dtype(out.dtype()).during("guided output")? } else { out.detach() };
        }
        Ok(forward)
    }

    /// This cycle's actions: `prev[s .. s + d] ++ new[d .. s]` (`new[0 .. s]` on the first).
    pub(super) fn rtc_executed(&self, chunk: &ActionChunk) -> Result<ActionChunk> {
        let rtc = self.rtc_profile()?;
        let d = chunk.shape.get(1).copied().unwrap_or(1);
        let previous = self.last.as_ref().map(|l| l.chunk.values.as_slice());
        let horizon = chunk.shape.first().copied().unwrap_or(0);
        let s = rtc.execute;
        if s + rtc.delay > horizon {
            let reason = format!("rtc: execute {s} + delay {} exceed the chunk of {horizon} actions", rtc.delay);
            return Err(EngineError::Mismatch { model: self.model.spec().id.clone(), reason });
        }
        let values = executed_rows(previous, &chunk.values, d, rtc.delay, s);
        let tensor = Tensor::from_vec(values.clone(), (s, d), chunk.tensor.device()).during("executed actions")?;
        Ok(ActionChunk { replan: chunk.replan, shape: vec![s, d], values, tensor })
    }
}
