//! VLA-Cache on the engine ([`crate::baselines::vla_cache`]): the reused tokens of a replan
//! chosen against the previous one, and the layers of a step with those rows taken from the
//! previous replan's same step and layer while the others are computed.

use std::collections::HashMap;

use candle_core::{DType, Tensor};
use wamachine_core::Hidden;

use super::paths::BranchRun;
use super::{Ctx, Engine, Step, Tally};
use crate::baselines::vla_cache::{patch_similarity, reused_tokens, VlaCacheProfile};
use crate::baselines::Method;
use crate::error::{During, EngineError, Result};
use crate::model::{Observation, TokenMap, WamModel};

/// What VLA-Cache keeps between replans and steps.
#[derive(Default)]
pub(super) struct VlaState {
    /// Per branch: the rows of the tokens reused this replan.
    reused: Vec<Vec<u32>>,
    /// Per branch: the positions of those tokens among the observation rows.
    positions: Vec<Vec<u32>>,
    /// Per (branch, stage): the observation rows' hidden states `[B, n, D]` at the output of
    /// every layer from the start layer on, from the last replan that ran the stage.
    cache: HashMap<(usize, usize), Vec<Tensor>>,
    /// Per branch: the attention score of each observation token, from the last replan's
    /// last step.
    relevance: Vec<Option<Vec<f64>>>,
}

impl<M: WamModel> Engine<M> {
    fn vla_profile(&self) -> Result<VlaCacheProfile> {
        self.profile
            .baselines
            .vla_cache
            .clone()
            .ok_or_else(|| EngineError::Usage("vla_cache: no [profile.baselines.vla_cache]".into()))
    }

    /// The reused tokens of every branch for the coming replan: static against the previous
    /// observation, not task-relevant (nothing before the first replan's cache exists).
    pub(super) fn select_tokens(&mut self, observation: &Observation) -> Result<()> {
        if self.profile.method != Method::VlaCache {
            return Ok(());
        }
        let profile = self.vla_profile()?;
        let branches = self.branches();
        self.vla.reused = vec![Vec::new(); branches];
        self.vla.positions = vec![Vec::new(); branches];
        self.vla.relevance.resize(branches, None);
        let Some(last) = &self.last else { return Ok(()) };
        for b in 0..branches {
            let Some(map) = self.model.token_map(b) else { continue };
            let mut similarity = Vec::new();
            for field in &map.fields {
                let image = |o: &Observation| -> Result<(Vec<f32>, (usize, usize, usize))> {
                    let t = o.get(&field.field).map_err(|e| self.model_err("observation tokens", e))?;
                    let dims = match *t.dims() {
                        [c, h, w] => (c, h, w),
                        [h, w] => (1, h, w),
                        _ => return Err(EngineError::Usage(format!("vla_cache: `{}` is not an image", field.field))),
                    };
                    let values = t.to_dtype(DType::F32).and_then(|t| t.flatten_all()).and_then(|t| t.to_vec1::<f32>());
                    Ok((values.during("observation image")?, dims))
                };
                let ((prev, dims), (cur, _)) = (image(&last.observation)?, image(observation)?);
                similarity.extend(patch_similarity(&prev, &cur, dims, field.grid));
            }
            let rows: Vec<usize> = map.fields.iter().flat_map(|f| f.rows.iter().copied()).collect();
            let chosen = reused_tokens(&similarity, self.vla.relevance[b].as_deref(), &profile);
            self.vla.positions[b] = chosen.iter().map(|&i| i as u32).collect();
            self.vla.reused[b] = chosen.iter().map(|&i| rows[i] as u32).collect();
        }
        Ok(())
    }

    /// The layers of one step under VLA-Cache: all rows through the layers before the start
    /// layer, then each layer with the reused rows taken from the cache of this stage (their
    /// keys and values serving the computed rows), the observation rows cached for the next
    /// replan; the relevance of the observation tokens read at the relevance layer of the
    /// last step.
    pub(super) fn vla_layers(
        &mut self,
        run: &BranchRun,
        h0: Hidden,
        sctx: &M::StepCtx,
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Hidden> {
        let b = run.branch;
        let layers = self.profile.branch[b].layer_split().num_layers();
        let Some(map) = self.model.token_map(b) else {
            return self.blocks(b, h0, 0..layers, sctx, cond);
        };
        let profile = self.vla_profile()?;
        let start = VlaCacheProfile::layer(profile.start_fraction, layers);
        let relevance_layer = VlaCacheProfile::layer(profile.relevance_layer_fraction, layers);
        let stage = run.stage();
        let last_stage = stage + 1 == self.profile.branch[b].stages;
        let obs_rows: Vec<u32> = map.fields.iter().flat_map(|f| f.rows.iter().map(|&r| r as u32)).collect();
        let cached = self.vla.cache.remove(&(b, stage));
        let reused = match &cached {
            Some(c) if c.len() == layers - start => self.vla.reused.get(b).cloned().unwrap_or_default(),
            _ => Vec::new(),
        };
        let device = self.model.spec().device.clone();
        let index = |v: &[u32]| Tensor::new(v, &device).during("row index");
        let n = h0.get(map.stream).and_then(flat).and_then(|t| t.dim(1)).during("token stream")?;
        let mut is_reused = vec![false; n];
        reused.iter().for_each(|&r| is_reused[r as usize] = true);
        let active: Vec<u32> = (0..n as u32).filter(|&r| !is_reused[r as usize]).collect();
        let (active_t, obs_t) = (index(&active)?, index(&obs_rows)?);
        let positions = index(&self.vla.positions.get(b).cloned().unwrap_or_default())?;
        let order = index(&splice_order(n, &reused))?;
        let mut h = h0;
        let mut outputs = Vec::with_capacity(layers - start);
        let mut l = 0;
        while l < layers {
            if l == relevance_layer && last_stage {
                let scores = self
                    .model
                    .attention_scores(b, &h, l, map.stream, &map.queries, sctx, cond)
                    .map_err(|e| self.model_err("attention scores", e))?;
                self.vla.relevance.resize(b + 1, None);
                self.vla.relevance[b] = scores.map(|s| obs_rows.iter().map(|&r| f64::from(s[r as usize])).collect());
            }
            if l < start {
                let end = if last_stage && (l + 1..start).contains(&relevance_layer) { relevance_layer } else { start };
                h = self.blocks(b, h, l..end, sctx, cond)?;
                l = end;
                continue;
            }
            h = if reused.is_empty() {
                self.blocks(b, h, l..l + 1, sctx, cond)?
            } else {
                let computed = self
                    .model
                    .block_rows(b, h, l, map.stream, &active_t, sctx, cond)
                    .map_err(|e| self.model_err("block rows", e))?;
                let from_cache = cached
                    .as_ref()
                    .map(|c| &c[l - start])
                    .ok_or_else(|| EngineError::Usage("vla_cache: no cache".into()))?;
                let from_cache =
                    from_cache.contiguous().and_then(|c| c.index_select(&positions, 1)).during("cached rows")?;
                splice(&computed, &map, &order, &from_cache).during("reused rows")?
            };
            outputs.push(rows_of(&h, &map, &obs_t).during("observation rows")?);
            l += 1;
        }
        if !ctx.anticipatory {
            self.vla.cache.insert((b, stage), outputs);
        }
        tally.count_tokens(b, n, layers - start, reused.len());
        Ok(h)
    }
}

/// A stream `[…tokens, D]` of one sample (batch 1) as `[1, N, D]`: every dim but the channels
/// is the token axis.
fn flat(t: &Tensor) -> candle_core::Result<Tensor> {
    let d = t.dims().last().copied().unwrap_or(1);
    t.reshape((1, (), d))
}

/// The rows `index` of the token map's stream, `[B, n, D]`.
fn rows_of(h: &Hidden, map: &TokenMap, index: &Tensor) -> candle_core::Result<Tensor> {
    flat(h.get(map.stream)?)?.contiguous()?.index_select(index, 1)
}

/// For every row of an `n`-row stream, where to find it in `[stream rows ; reused rows]`: its
/// own row, or `n + i` for the i-th reused row.
fn splice_order(n: usize, reused: &[u32]) -> Vec<u32> {
    let mut order: Vec<u32> = (0..n as u32).collect();
    for (i, &r) in reused.iter().enumerate() {
        order[r as usize] = (n + i) as u32;
    }
    order
}

/// The stream with its reused rows replaced by `cached` `[B, n_reused, D]` ([`splice_order`]).
fn splice(h: &Hidden, map: &TokenMap, order: &Tensor, cached: &Tensor) -> candle_core::Result<Hidden> {
    h.map(|stream, t| {
        if stream != map.stream {
            return Ok(t.clone());
        }
        let x = flat(t)?;
        Tensor::cat(&[&x, &cached.to_dtype(x.dtype())?], 1)?.contiguous()?.index_select(order, 1)?.reshape(t.shape())
    })
}
