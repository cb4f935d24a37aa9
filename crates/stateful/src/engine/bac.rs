//! BAC on the engine ([`crate::baselines::bac`]): the layers of a step computed where the
//! branch's update table says so, their residuals cached, and reused in between; and the
//! calibration replan that records every layer's residual at every step.

use candle_core::DType;
use wamachine_core::Hidden;

use super::paths::BranchRun;
use super::{ActionChunk, Ctx, Engine, Halt, Step, Tally};
use crate::baselines::bac::update_table;
use crate::error::{During, EngineError, Result};
use crate::model::{Observation, WamModel};

/// A calibration replan's residuals: `[branch][layer][step]`, each flattened over its streams.
pub type LayerResiduals = Vec<Vec<Vec<Vec<f32>>>>;

impl<M: WamModel> Engine<M> {
    /// The layers of one step under BAC, and how many were reused: layer ℓ is computed at the
    /// stages of its update set and on the first step of the replan, else
    /// `h_{ℓ+1} = h_ℓ + R_ℓ`. Runs of layers with the same update set go as one segment (the
    /// sum of their residuals is the segment's), whose residual is kept only while a later
    /// stage of the replan reuses it.
    pub(super) fn bac_layers(
        &self,
        run: &mut BranchRun,
        h0: Hidden,
        sctx: &M::StepCtx,
        cond: &M::Condition,
    ) -> Step<(Hidden, usize)> {
        let b = run.branch;
        let config = self
            .profile
            .baselines
            .bac
            .as_ref()
            .ok_or_else(|| EngineError::Usage("bac: no [profile.baselines.bac]".into()))?;
        let bp = &self.profile.branch[b];
        let layers = bp.layer_split().num_layers();
        let table = update_table(&config.branch[b], layers, bp.stages, config.updates);
        let stage = run.stage();
        if run.bac.len() != layers {
            run.bac = vec![None; layers];
        }
        let (mut h, mut skipped, mut start) = (h0, 0, 0);
        while start < layers {
            let end = (start..layers).find(|&l| table[l] != table[start]).unwrap_or(layers);
            match (&run.bac[start], table[start][stage]) {
                (Some(residual), false) => {
                    h = h.add_scaled(residual, &vec![1.0; h.len()]).during("BAC reuse")?;
                    skipped += end - start;
                }
                _ => {
                    let next = self.blocks(b, h.clone(), start..end, sctx, cond)?;
                    let reused_later = table[start][stage + 1..].iter().any(|update| !update);
                    run.bac[start] = if reused_later { Some(next.sub(&h).during("BAC residual")?) } else { None };
                    h = next;
                }
            }
            start = end;
        }
        Ok((h, skipped))
    }

    /// The layers of one calibration step, layer by layer, each residual recorded.
    pub(super) fn recorded_layers(
        &mut self,
        run: &BranchRun,
        h0: Hidden,
        sctx: &M::StepCtx,
        cond: &M::Condition,
    ) -> Step<Hidden> {
        let b = run.branch;
        let layers = self.profile.branch[b].layer_split().num_layers();
        let mut h = h0;
        let mut residuals = Vec::with_capacity(layers);
        for l in 0..layers {
            let next = self.blocks(b, h.clone(), l..l + 1, sctx, cond)?;
            let r = next.sub(&h).during("residual")?;
            let mut flat = Vec::new();
            for (_, t) in r.iter() {
                flat.extend(
                    t.to_dtype(DType::F32)
                        .and_then(|t| t.flatten_all())
                        .and_then(|t| t.to_vec1::<f32>())
                        .during("residual read")?,
                );
            }
            residuals.push(flat);
            h = next;
        }
        let recording = self.recording.as_mut().ok_or_else(|| EngineError::Usage("no calibration recording".into()))?;
        if recording.len() <= b {
            recording.resize(b + 1, vec![Vec::new(); layers]);
        }
        for (l, r) in residuals.into_iter().enumerate() {
            recording[b][l].push(r);
        }
        Ok(h)
    }

    /// BAC's calibration: the native replan of `observation` with the noise of replan
    /// `replan`, untimed, every layer's residual recorded at every step (for
    /// [`crate::baselines::bac::Calibration`]); no retained state touched.
    pub fn calibrate_bac(&mut self, observation: &Observation, replan: usize) -> Result<(ActionChunk, LayerResiduals)> {
        let mut cond = self.model.condition(observation).map_err(|e| self.model_err("condition", e))?;
        let ctx = Ctx::reference(replan);
        let mut tally = Tally::new(self.branches());
        self.recording = Some(Vec::new());
        let outcome =
            self.run_fresh(&mut cond, ctx, &mut tally).and_then(|runs| self.read_out(&runs, &cond, ctx, &mut tally));
        let recorded = self.recording.take().unwrap_or_default();
        match outcome {
            Ok((_, actions)) => Ok((actions, recorded)),
            Err(Halt::Error(e)) => Err(e),
            Err(Halt::NonFinite(event)) => Err(EngineError::Unrecoverable { replan, event }),
        }
    }
}
