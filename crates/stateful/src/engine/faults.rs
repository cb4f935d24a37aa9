//! Test-only NaN injection (feature `faults`): one-shot [`Fault`]s overwrite a value with NaN
//! right where the engine produces it, so that the detection points of [`crate::safety`] and
//! the fallback can be exercised. Each hook is called from exactly one place of the engine.

use candle_core::Tensor;
use wamachine_solver::{History, SolverState};

use super::paths::BranchRun;
use super::{Ctx, Engine};
use crate::error::{During, Result};
use crate::model::WamModel;
use crate::residual_rescale::LayerState;
use crate::safety::{nan_like, During as Phase, Fault, FaultTarget};

impl<M: WamModel> Engine<M> {
    /// Schedules a one-shot NaN injection.
    pub fn inject(&mut self, fault: Fault) {
        self.faults.push(fault);
    }

    /// [`FaultTarget::ModelOutput`]: the outputs of a step, before its finiteness read.
    pub(super) fn corrupt_outputs(
        &mut self,
        ctx: Ctx,
        branch: usize,
        stage: usize,
        mut outputs: Vec<Tensor>,
    ) -> Result<Vec<Tensor>> {
        let Some(during) = phase(ctx) else {
            return Ok(outputs);
        };
        for (track, out) in outputs.iter_mut().enumerate() {
            if take(&mut self.faults, ctx.replan, FaultTarget::ModelOutput { branch, track, stage, during }) {
                *out = nan_like(out).during("fault injection")?;
            }
        }
        Ok(outputs)
    }

    /// [`FaultTarget::MiddleResidual`], [`FaultTarget::ProbeResidual`]: a new layer state, after
    /// its finiteness read, as it is stored.
    pub(super) fn corrupt_layer_state(&mut self, ctx: Ctx, branch: usize, mut layer: LayerState) -> Result<LayerState> {
        let Some(during) = phase(ctx) else {
            return Ok(layer);
        };
        if take(&mut self.faults, ctx.replan, FaultTarget::MiddleResidual { branch, during }) {
            layer.middle = layer.middle.map(|_, t| nan_like(t)).during("fault injection")?;
        }
        if take(&mut self.faults, ctx.replan, FaultTarget::ProbeResidual { branch, during }) {
            layer.probe = layer.probe.map(|_, t| nan_like(t)).during("fault injection")?;
        }
        Ok(layer)
    }

    /// [`FaultTarget::SolverHistory`]: the retained states at the end of a prefix.
    pub(super) fn corrupt_prefix_states(&mut self, ctx: Ctx, runs: &mut [BranchRun]) -> Result<()> {
        for run in runs {
            for track in 0..run.states.len() {
                if take(&mut self.faults, ctx.replan, FaultTarget::SolverHistory { branch: run.branch, track }) {
                    run.states[track] = corrupt_state(&run.states[track]).during("fault injection")?;
                }
            }
        }
        Ok(())
    }

    /// [`FaultTarget::Action`]: the readout, before the action read.
    pub(super) fn corrupt_action(&mut self, ctx: Ctx, actions: Tensor) -> Result<Tensor> {
        if !ctx.reference && take(&mut self.faults, ctx.replan, FaultTarget::Action) {
            return nan_like(&actions).during("fault injection");
        }
        Ok(actions)
    }

    /// [`FaultTarget::Endpoint`], [`FaultTarget::Direction`]: x̄ and d of replan `replan`, as
    /// they are retained.
    pub(super) fn corrupt_retained(&mut self, replan: usize) -> Result<()> {
        let Some(retained) = self.retained.as_mut() else {
            return Ok(());
        };
        for (branch, tracks) in retained.iter_mut().enumerate() {
            for (track, r) in tracks.iter_mut().enumerate() {
                let Some(r) = r else { continue };
                if take(&mut self.faults, replan, FaultTarget::Endpoint { branch, track }) {
                    r.endpoint = nan_like(&r.endpoint).during("fault injection")?;
                }
                if take(&mut self.faults, replan, FaultTarget::Direction { branch, track }) {
                    r.direction = nan_like(&r.direction).during("fault injection")?;
                }
            }
        }
        Ok(())
    }
}

/// Removes a scheduled fault of `target` in replan `replan`; true if there was one.
fn take(faults: &mut Vec<Fault>, replan: usize, target: FaultTarget) -> bool {
    let fault = Fault { replan, target };
    match faults.iter().position(|f| *f == fault) {
        Some(i) => {
            faults.remove(i);
            true
        }
        None => false,
    }
}

/// Where the work of `ctx` injects faults: prefix or foreground, never the native reference.
fn phase(ctx: Ctx) -> Option<Phase> {
    match (ctx.reference, ctx.anticipatory) {
        (true, _) => None,
        (false, true) => Some(Phase::Prefix),
        (false, false) => Some(Phase::Foreground),
    }
}

/// NaN in the history x0 if the state has one, else in the latent.
fn corrupt_state(state: &SolverState) -> candle_core::Result<SolverState> {
    Ok(match state.history() {
        History::PrevX0 { x0, sigma } => SolverState::new(
            state.stage(),
            state.latent().clone(),
            History::PrevX0 { x0: nan_like(x0)?, sigma: *sigma },
        ),
        History::Empty => SolverState::new(state.stage(), nan_like(state.latent())?, History::Empty),
    })
}
