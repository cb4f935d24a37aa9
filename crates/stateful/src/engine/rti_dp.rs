//! RTI-DP on the engine ([`crate::baselines::rti_dp`]): a later replan's branches start from
//! the warm start of the previous replan's final samples at their entry stage, run their few
//! calls (the last one's clean estimate as the sample when they stop short of the end), and are
//! relaxed towards the warm start; the replan executes `execute` actions.

use candle_core::{DType, Tensor};
use wamachine_solver::{History, SolverState};

use super::paths::{BranchRun, ReplanInit};
use super::{ActionChunk, Ctx, Engine, Step, Tally};
use crate::baselines::rti_dp::{advance_rows, advance_slots, relax, RtiDpProfile, WarmStart};
use crate::error::{During, EngineError, Result};
use crate::machine::PathKind;
use crate::model::WamModel;

impl<M: WamModel> Engine<M> {
    fn rti_dp_profile(&self) -> Result<RtiDpProfile> {
        self.profile
            .baselines
            .rti_dp
            .clone()
            .ok_or_else(|| EngineError::Usage("rti_dp: no [profile.baselines.rti_dp]".into()))
    }

    /// A later RTI-DP replan (module docs).
    pub(super) fn run_rti_dp(&mut self, cond: &mut M::Condition, ctx: Ctx, tally: &mut Tally) -> Step<Vec<BranchRun>> {
        let config = self.rti_dp_profile()?;
        let (init, warm) = self.rti_dp_init(&config, cond, ctx)?;
        let mut runs: Vec<BranchRun> = Vec::new();
        let mut samples = Vec::new();
        for (b, rb) in config.branch.iter().enumerate() {
            self.prepare(b, cond, &samples, ctx, tally)?;
            let mut run = self.start_run(b, PathKind::Refresh, cond, &init, ctx)?;
            let stages = self.profile.branch[b].stages;
            let end = rb.entry_stage + rb.steps;
            if end == stages {
                self.advance(&mut run, cond, stages, ctx, tally)?;
            } else {
                self.advance(&mut run, cond, end - 1, ctx, tally)?;
                self.step_to_clean(&mut run, cond, ctx, tally)?;
            }
            if rb.relaxation != 1.0 {
                self.relax_run(&mut run, &warm[b], rb.relaxation, cond)?;
            }
            samples.push(run.sample()?);
            runs.push(run);
        }
        Ok(runs)
    }

    /// The entry latents of every branch and track (the warm start, re-noised to the entry σ
    /// where the profile says so, or the model's fresh latent), with the warm starts kept for
    /// the relaxation. Noise comes from the replan's own generator in branch and track order.
    fn rti_dp_init(
        &self,
        config: &RtiDpProfile,
        cond: &M::Condition,
        ctx: Ctx,
    ) -> Step<(ReplanInit, Vec<Vec<Option<Tensor>>>)> {
        let last = self
            .last
            .as_ref()
            .ok_or_else(|| EngineError::Usage("rti_dp: a later replan without a previous one".into()))?;
        let spec = self.model.spec();
        let horizon = last.chunk.shape.first().copied().unwrap_or(1).max(1);
        let mut noise = self.key.replan_noise(ctx.replan);
        let (mut latents, mut stages, mut warms) = (Vec::new(), Vec::new(), Vec::new());
        for (b, (bs, rb)) in spec.branches.iter().zip(&config.branch).enumerate() {
            let (mut tracks, mut warm_tracks) = (Vec::new(), Vec::new());
            for (k, ts) in bs.tracks.iter().enumerate() {
                let eps = noise.standard_normal(ts.shape.as_slice(), &spec.device).during("noise")?;
                let solver = self.model.solver(b, k, cond).map_err(|e| self.model_err("solver", e))?;
                let sigma = solver.schedule().sigma(rb.entry_stage).during("σ of the entry stage")?;
                let previous = &last.samples[b].tracks[k];
                let kind = rb.warm.get(&ts.name).copied().unwrap_or(WarmStart::Fresh);
                let warm = match kind {
                    WarmStart::Actions => Some(self.advanced_actions(b, k, previous, config.execute)?),
                    WarmStart::Interpolate => {
                        let shift = config.execute as f64 * (ts.slots().saturating_sub(1)) as f64 / horizon as f64;
                        Some(advance_slots(previous, ts.time_axis, shift).during("warm start")?)
                    }
                    WarmStart::Keep => Some(previous.clone()),
                    WarmStart::Fresh => None,
                };
                let latent = match &warm {
                    Some(w) if rb.renoise => {
                        solver.prediction().noised(w, &eps, sigma).during("re-noised warm start")?
                    }
                    Some(w) => w.clone(),
                    None => {
                        self.model.fresh_latent(b, k, &eps, sigma).map_err(|e| self.model_err("fresh latent", e))?
                    }
                };
                tracks.push(latent);
                warm_tracks.push(warm);
            }
            latents.push(tracks);
            stages.push(rb.entry_stage);
            warms.push(warm_tracks);
        }
        Ok((ReplanInit { latents, stages }, warms))
    }

    /// The action track's sample with its chunk advanced by `executed` actions.
    fn advanced_actions(&self, b: usize, k: usize, previous: &Tensor, executed: usize) -> Step<Tensor> {
        if self.model.action_track() != Some((b, k)) {
            let reason = format!(
                "rti_dp: branch {b} track {k} is not the model's action track ({:?})",
                self.model.action_track()
            );
            return Err(EngineError::Mismatch { model: self.model.spec().id.clone(), reason }.into());
        }
        let rows = self
            .model
            .action_rows(&previous.to_dtype(DType::F32).during("action rows")?)
            .map_err(|e| self.model_err("action rows", e))?;
        let rows = advance_rows(&rows, executed).during("advanced actions")?;
        Ok(self.model.with_action_rows(previous, &rows).map_err(|e| self.model_err("with action rows", e))?)
    }

    /// `x = w + λ·(x̂ − w)` on every warm-started track of a finished run.
    fn relax_run(&self, run: &mut BranchRun, warm: &[Option<Tensor>], lambda: f64, cond: &M::Condition) -> Step<()> {
        for (k, w) in warm.iter().enumerate() {
            let Some(w) = w else { continue };
            let relaxed = relax(w, run.states[k].latent(), lambda).during("relaxation")?;
            let stage = run.states[k].stage();
            let solver = self.model.solver(run.branch, k, cond).map_err(|e| self.model_err("solver", e))?;
            run.states[k] = solver.resume(SolverState::new(stage, relaxed, History::Empty)).during("relaxed sample")?;
        }
        Ok(())
    }

    /// The first `execute` actions of the chunk.
    pub(super) fn rti_dp_executed(&self, chunk: &ActionChunk) -> Result<ActionChunk> {
        let execute = self.rti_dp_profile()?.execute;
        head(chunk, execute)
    }
}

/// The first `n` rows of a `[H, D]` chunk (all of them if it has fewer).
pub(super) fn head(chunk: &ActionChunk, n: usize) -> Result<ActionChunk> {
    let h = chunk.shape.first().copied().unwrap_or(0);
    let d = chunk.shape.get(1).copied().unwrap_or(1);
    let n = n.min(h);
    let tensor = chunk.tensor.narrow(0, 0, n).during("executed actions")?;
    Ok(ActionChunk { replan: chunk.replan, shape: vec![n, d], values: chunk.values[..n * d].to_vec(), tensor })
}
