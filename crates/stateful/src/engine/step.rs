//! One denoising step of a branch:
//!
//! ```text
//!   model inputs ─► embed ─► head [0,q) ─► probe [q,s) ─► RR gate on p_i = h_s − h_q
//!                                                        ├─ reuse:     h_e = h_s + α·R_a
//!                                                        └─ recompute: middle [s,e), new (p_a, R_a)
//!                ─► tail [e,L) ─► output ─► one finiteness read ─► solver update
//! ```
//!
//! Without RR the layers are one `blocks(0..L)` — or, under a baseline accelerator, BAC's
//! scheduled layers or VLA-Cache's layers with reused rows; RTC guides the step's outputs
//! (`rtc.rs`). Embed to probe and middle to output are DiT spans; the gate with its host read
//! and the reuse lie between them, the finiteness read and the solver update after them.

use std::ops::Range;

use candle_core::Tensor;
use wamachine_core::{Hidden, Segment};
use wamachine_solver::{History, SolverError, SolverState};

use super::paths::BranchRun;
use super::{Ctx, Engine, Halt, Step, Tally};
use crate::baselines::Method;
use crate::error::{During, EngineError};
use crate::machine::{Decision, RrDecision};
use crate::metrics::SpanKind;
use crate::model::{StepInput, TrackInput, WamModel};
use crate::residual_rescale::{hidden_flag, reuse, LayerState};
use crate::safety::{finite_flags, NonFiniteSource};

/// What the forward of one step produced.
pub(super) struct Forward {
    /// The solver model output of every track.
    pub outputs: Vec<Tensor>,
    /// The RR decision (`None` where RR does not run).
    pub decision: Option<RrDecision>,
    /// (p_a, R_a) of a step that ran the middle under RR, stored once it reads finite.
    pub layer: Option<LayerState>,
    /// Layers reused instead of evaluated outside RR (BAC).
    pub skipped: usize,
}

impl<M: WamModel> Engine<M> {
    /// One denoising step of a branch: forward, finiteness read, layer state and RR decision
    /// kept, solver update, counters.
    pub(super) fn step(&mut self, run: &mut BranchRun, cond: &M::Condition, ctx: Ctx, tally: &mut Tally) -> Step<()> {
        let (b, stage) = (run.branch, run.stage());
        let input = run.input()?;
        let forward = if self.rtc_guides(run, ctx) {
            self.guided_forward(run, &input, cond, ctx, tally)?
        } else {
            self.forward(run, &input, cond, ctx, tally)?
        };
        let Forward { outputs, decision, layer, skipped } = forward;
        #[cfg(feature = "faults")]
        let outputs = self.corrupt_outputs(ctx, b, stage, outputs)?;
        check_step(&outputs, layer.as_ref(), b, stage, ctx, tally)?;
        if let Some(layer) = layer {
            #[cfg(feature = "faults")]
            let layer = self.corrupt_layer_state(ctx, b, layer)?;
            run.layer = Some(layer);
        }
        let reused = matches!(decision, Some(RrDecision::Reuse { .. }));
        if let (Some(decision), false) = (decision, ctx.reference) {
            let residual =
                Decision::Residual { branch: b, stage, path: run.path, anticipatory: ctx.anticipatory, decision };
            self.machine.record(ctx.replan, residual);
        }
        let bp = &self.profile.branch[b];
        run.update(&outputs, bp.retain_stage, ctx)?;
        let split = bp.layer_split();
        let skipped = if reused { split.skipped_on_reuse() } else { skipped };
        tally.count_step(b, ctx.anticipatory, split.num_layers(), skipped);
        Ok(())
    }

    /// A step whose trajectory stops here: the call's clean estimate x̂0 of every track is the
    /// sample (one call at the stage's σ, then straight to σ = 0; RTI-DP's short replans).
    pub(super) fn step_to_clean(
        &mut self,
        run: &mut BranchRun,
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<()> {
        let (b, stage) = (run.branch, run.stage());
        let input = run.input()?;
        let Forward { outputs, skipped, .. } = self.forward(run, &input, cond, ctx, tally)?;
        check_step(&outputs, None, b, stage, ctx, tally)?;
        let bp = &self.profile.branch[b];
        for (k, out) in outputs.iter().enumerate() {
            let track = &input.tracks[k];
            let solver = &run.solvers[k];
            let x0 = solver.prediction().denoised(&track.latent, out, track.sigma).during("clean estimate")?;
            let x0 = x0.to_dtype(run.states[k].latent().dtype()).during("clean estimate")?;
            run.states[k] = solver.resume(SolverState::new(bp.stages, x0, History::Empty)).during("clean sample")?;
        }
        tally.count_step(b, ctx.anticipatory, bp.layer_split().num_layers(), skipped);
        Ok(())
    }

    /// embed → layers → output, in DiT spans; the layers are `blocks(0..L)` where neither RR nor
    /// a layer-level accelerator runs.
    pub(super) fn forward(
        &mut self,
        run: &mut BranchRun,
        input: &StepInput,
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Forward> {
        let b = run.branch;
        self.begin_span(ctx, b, SpanKind::Step);
        let (h0, sctx) = self.model.embed(b, input, cond).map_err(|e| self.model_err("embed", e))?;
        let (h_l, decision, layer, skipped) = if run.rr {
            let (h_l, decision, layer) = self.rr_layers(run, h0, &sctx, cond, ctx, tally)?;
            (h_l, Some(decision), layer, 0)
        } else {
            let (h_l, skipped) = self.plain_layers(run, h0, &sctx, cond, ctx, tally)?;
            (h_l, None, None, skipped)
        };
        let outputs = self.model.output(b, h_l, &sctx, input, cond).map_err(|e| self.model_err("output", e))?;
        self.end_span(ctx);
        if outputs.len() != run.states.len() {
            let reason =
                format!("branch {b}: output returned {} tensors for {} tracks", outputs.len(), run.states.len());
            return Err(EngineError::Mismatch { model: self.model.spec().id.clone(), reason }.into());
        }
        Ok(Forward { outputs, decision, layer, skipped })
    }

    /// The layers of a step without RR: BAC's scheduled layers, VLA-Cache's layers with reused
    /// rows, or `blocks(0..L)` (always so for the native reference); with the layers reused.
    fn plain_layers(
        &mut self,
        run: &mut BranchRun,
        h0: Hidden,
        sctx: &M::StepCtx,
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<(Hidden, usize)> {
        if self.recording.is_some() {
            return Ok((self.recorded_layers(run, h0, sctx, cond)?, 0));
        }
        if !ctx.reference {
            match self.profile.method {
                Method::Bac => return self.bac_layers(run, h0, sctx, cond),
                Method::VlaCache => return Ok((self.vla_layers(run, h0, sctx, cond, ctx, tally)?, 0)),
                _ => {}
            }
        }
        let l = self.profile.branch[run.branch].layer_split().num_layers();
        Ok((self.blocks(run.branch, h0, 0..l, sctx, cond)?, 0))
    }

    /// The layers under RR: head and probe, the gate on `p_i = h_s − h_q` outside the DiT spans,
    /// then the middle reused (`h_e = h_s + α·R_a`) or run (the new `p_a = p_i`,
    /// `R_a = h_e − h_s`), then the tail.
    fn rr_layers(
        &mut self,
        run: &BranchRun,
        h0: Hidden,
        sctx: &M::StepCtx,
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<(Hidden, RrDecision, Option<LayerState>)> {
        let b = run.branch;
        let split = self.profile.branch[b].layer_split();
        let h_q = self.blocks(b, h0, split.range(Segment::Head), sctx, cond)?;
        let h_s = self.blocks(b, h_q.clone(), split.range(Segment::Probe), sctx, cond)?;
        self.end_span(ctx);
        let p = h_s.sub(&h_q).during("probe residual")?;
        let decision = self.rr_gate(run, &p, ctx, tally)?;
        let reused = match (&decision, &run.layer) {
            (RrDecision::Reuse { streams, .. }, Some(state)) => Some(reuse(&h_s, state, streams).during("RR reuse")?),
            _ => None,
        };
        self.begin_span(ctx, b, SpanKind::Step);
        let (h_e, layer) = match reused {
            Some(h_e) => (h_e, None),
            None => {
                let h_e = self.blocks(b, h_s.clone(), split.range(Segment::Middle), sctx, cond)?;
                let middle = h_e.sub(&h_s).during("middle residual")?;
                (h_e, Some(LayerState { probe: p, middle }))
            }
        };
        let h_l = self.blocks(b, h_e, split.range(Segment::Tail), sctx, cond)?;
        Ok((h_l, decision, layer))
    }

    /// The RR decision of the step: `Establish` on the path's first step, else
    /// [`crate::residual_rescale::RrGate::decide`] under the profile's forced verdict (one host
    /// read).
    fn rr_gate(&self, run: &BranchRun, p: &Hidden, ctx: Ctx, tally: &mut Tally) -> Step<RrDecision> {
        let Some(state) = &run.layer else {
            return Ok(RrDecision::Establish);
        };
        let (b, stage) = (run.branch, run.stage());
        let forced = self.key.forced_rr(self.profile.rr.force, ctx.replan, b, stage, run.path);
        let gated = self.gate.decide(p, state, forced).during("RR gate")?;
        tally.host_reads += 1;
        let decision = gated.map_err(|source| ctx.non_finite(source, Some(b), None, Some(stage)))?;
        tally.count_gate(b, &decision);
        Ok(decision)
    }

    pub(super) fn blocks(
        &self,
        b: usize,
        h: Hidden,
        layers: Range<usize>,
        sctx: &M::StepCtx,
        cond: &M::Condition,
    ) -> Step<Hidden> {
        self.model.blocks(b, h, layers, sctx, cond).map_err(|e| Halt::Error(self.model_err("blocks", e)))
    }
}

impl BranchRun {
    /// The model inputs of every track at the current stage.
    fn input(&self) -> Step<StepInput> {
        let stage = self.stage();
        let tracks = self
            .solvers
            .iter()
            .zip(&self.states)
            .map(|(s, st)| {
                Ok(TrackInput {
                    latent: s.model_input(st)?,
                    sigma: s.schedule().sigma(stage)?,
                    time: s.schedule().time_input(stage)?,
                })
            })
            .collect::<std::result::Result<Vec<_>, SolverError>>()
            .during("model input")?;
        Ok(StepInput { stage, tracks })
    }

    /// Advances every track by its model output; x_r is kept when a track enters the retain
    /// stage.
    fn update(&mut self, outputs: &[Tensor], retain: usize, ctx: Ctx) -> Step<()> {
        let (b, stage) = (self.branch, self.stage());
        for (k, out) in outputs.iter().enumerate() {
            let next = match self.solvers[k].step(&self.states[k], out) {
                Ok(next) => next,
                Err(SolverError::NonFinite { .. }) => {
                    return Err(ctx.non_finite(NonFiniteSource::ModelOutput, Some(b), Some(k), Some(stage)));
                }
                Err(source) => return Err(EngineError::Solver { during: "step".into(), source }.into()),
            };
            if next.stage() == retain {
                self.captured[k] = Some(next.latent().clone());
            }
            self.states[k] = next;
        }
        Ok(())
    }
}

/// The one read of a step: every model output and the (p_a, R_a) about to be stored. A
/// non-finite output names its track; a non-finite new residual, the step's hidden state.
fn check_step(
    outputs: &[Tensor],
    layer: Option<&LayerState>,
    b: usize,
    stage: usize,
    ctx: Ctx,
    tally: &mut Tally,
) -> Step<()> {
    let layer_flags = match layer {
        Some(ls) => vec![hidden_flag(&ls.probe).during("flag")?, hidden_flag(&ls.middle).during("flag")?],
        None => Vec::new(),
    };
    let tensors: Vec<&Tensor> = outputs.iter().chain(&layer_flags).collect();
    let flags = finite_flags(&tensors).during("finiteness of the step")?;
    tally.host_reads += 1;
    match flags.iter().position(|ok| !ok) {
        None => Ok(()),
        Some(k) if k < outputs.len() => {
            Err(ctx.non_finite(NonFiniteSource::ModelOutput, Some(b), Some(k), Some(stage)))
        }
        Some(_) => Err(ctx.non_finite(NonFiniteSource::Hidden, Some(b), None, Some(stage))),
    }
}
