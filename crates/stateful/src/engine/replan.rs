//! A replan on the real observation, top to bottom: encode it, let the machine decide the path
//! (with the OR score of a ready prefix), run the path and read the actions — restarting once
//! as the fresh-noise fallback on a non-finite value —, retain x̄ and d, record. Then the
//! anticipatory prefix of the next replan, and the untimed native reference.

use candle_core::DType;

use super::paths::{BranchRun, PrefixRun};
use super::{ActionChunk, Ctx, Engine, Halt, LastReplan, ReplanOutput, Step, Tally};
use crate::baselines::Method;
use crate::error::{During, EngineError, Result};
use crate::machine::{Phase, PrefixOutcome, RefreshReason, ReplanStart};
use crate::metrics::ReplanPath;
use crate::model::{BranchSample, Observation, WamModel};
use crate::observation_rebind::consistency;
use crate::safety::{NonFiniteEvent, NonFiniteSource};
use crate::trajectory_remap::{self, Retained};

/// A replan's finished trajectories, their final samples and the action chunk read from them.
struct Completed {
    path: ReplanPath,
    runs: Vec<BranchRun>,
    samples: Vec<BranchSample>,
    actions: ActionChunk,
}

impl<M: WamModel> Engine<M> {
    /// One replan on the real observation: decides the path (first, continue the prefix,
    /// refresh), runs it, and returns the action chunk. Never returns a non-finite action.
    pub fn replan(&mut self, observation: &Observation) -> Result<ReplanOutput> {
        if self.machine.phase() == Phase::PrefixRunning {
            // `anticipate` was not called: the next replan has no prefix.
            self.machine.prefix_ended(PrefixOutcome::NoForecast)?;
        }
        let t = self.machine.replan();
        let mut tally = self.take_next();
        let (mut cond, encode_ms) = self.timed("condition", |m| m.condition(observation))?;
        tally.encode_ms = encode_ms;
        let (start, or_score) = self.observe(observation, t, &mut tally)?;
        self.rtc = self.rtc_reference()?;
        self.select_tokens(observation)?;
        let Completed { path, runs, samples, actions } = self.run_with_fallback(start, &mut cond, t, &mut tally)?;

        self.retained = if self.profile.mechanisms.tr { Some(self.retain(&runs)?) } else { None };
        #[cfg(feature = "faults")]
        self.corrupt_retained(t)?;
        let executed = match self.profile.method {
            Method::RtiDp => self.rti_dp_executed(&actions)?,
            Method::Rtc => self.rtc_executed(&actions)?,
            _ => actions.clone(),
        };
        self.last = Some(LastReplan { cond, samples, observation: observation.clone(), chunk: actions });
        let foreground = self.clock.take();
        let record = tally.into_record(t, path, or_score, self.machine.kappa(), foreground);
        self.records.push(record.clone());
        self.machine.actions_emitted()?;
        self.drain_trace();
        Ok(ReplanOutput { actions: executed, record })
    }

    /// The machine's decision on the real observation, scoring a ready prefix's predicted
    /// observation against it (one host read) under the profile's forced OR verdict.
    fn observe(
        &mut self,
        observation: &Observation,
        t: usize,
        tally: &mut Tally,
    ) -> Result<(ReplanStart, Option<f64>)> {
        let (score, forced) = if self.machine.prefix_ready() {
            let prefix =
                self.prefix.as_ref().ok_or_else(|| EngineError::Usage("a ready prefix without state".into()))?;
            let inputs = self
                .model
                .score_inputs(&prefix.predicted, observation)
                .map_err(|e| self.model_err("score inputs", e))?;
            let score = consistency(&inputs, &self.profile.or.component)?;
            tally.host_reads += 1;
            (Some(score), self.key.forced_or(self.profile.or.force, t))
        } else {
            (None, None)
        };
        let or_score = score.as_ref().map(|c| c.score);
        Ok((self.machine.observe(score, forced)?, or_score))
    }

    /// Runs the path the machine chose and reads the actions. A non-finite value restarts the
    /// replan as the fresh-noise fallback with every retained state dropped; one inside that
    /// fallback is unrecoverable.
    fn run_with_fallback(
        &mut self,
        mut start: ReplanStart,
        cond: &mut M::Condition,
        t: usize,
        tally: &mut Tally,
    ) -> Result<Completed> {
        let ctx = Ctx::foreground(t);
        let mut prefix = self.prefix.take();
        let mut path = ReplanPath::from(start);
        if path == ReplanPath::Fallback {
            self.drop_state();
        }
        loop {
            let outcome = self.run_path(start, prefix.take(), cond, ctx, tally).and_then(|runs| {
                let (samples, actions) = self.read_out(&runs, cond, ctx, tally)?;
                Ok(Completed { path, runs, samples, actions })
            });
            match outcome {
                Ok(completed) => return Ok(completed),
                Err(Halt::Error(e)) => return Err(e),
                Err(Halt::NonFinite(event)) => {
                    start = ReplanStart::Refresh(RefreshReason::NonFinite(event.source));
                    self.fall_back(event, tally)?;
                    path = ReplanPath::Fallback;
                }
            }
        }
    }

    /// The trajectories of one path: the accepted prefix continued, a refresh from the TR init
    /// (the rejected prefix's own), or every stage from fresh noise (first replan, fallback).
    fn run_path(
        &mut self,
        start: ReplanStart,
        prefix: Option<PrefixRun>,
        cond: &mut M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Vec<BranchRun>> {
        match (start, prefix) {
            (ReplanStart::Continue, Some(prefix)) => self.run_continue(prefix, cond, ctx, tally),
            (ReplanStart::Continue, None) => Err(EngineError::Usage("an accepted prefix without state".into()).into()),
            (ReplanStart::Refresh(reason), prefix) if !matches!(reason, RefreshReason::NonFinite(_)) => {
                if self.profile.method == Method::RtiDp && self.last.is_some() {
                    self.run_rti_dp(cond, ctx, tally)
                } else {
                    self.run_refresh(prefix.map(|p| p.init), cond, ctx, tally)
                }
            }
            _ => self.run_fresh(cond, ctx, tally),
        }
    }

    /// A detection inside the replan: logged, counted and traced; every retained state is
    /// dropped for the fallback, unless this replan already is the fallback.
    fn fall_back(&mut self, event: NonFiniteEvent, tally: &mut Tally) -> Result<()> {
        self.note_non_finite(event.clone(), tally);
        if self.machine.non_finite(event.source).is_err() {
            self.drain_trace();
            return Err(EngineError::Unrecoverable { replan: event.replan, event });
        }
        self.drop_state();
        Ok(())
    }

    /// The final samples of every branch, and the readout from them with its one host read; a
    /// non-finite action halts the replan.
    pub(super) fn read_out(
        &mut self,
        runs: &[BranchRun],
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<(Vec<BranchSample>, ActionChunk)> {
        let samples = runs.iter().map(BranchRun::sample).collect::<Step<Vec<_>>>()?;
        let (tensor, readout_ms) = self.timed("readout", |m| m.readout(&samples, cond))?;
        tally.readout_ms += readout_ms;
        #[cfg(feature = "faults")]
        let tensor = self.corrupt_action(ctx, tensor)?;
        let values = tensor
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .during("action read")?;
        tally.host_reads += 1;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(ctx.non_finite(NonFiniteSource::Action, None, None, None));
        }
        Ok((samples, ActionChunk { replan: ctx.replan, shape: tensor.dims().to_vec(), values, tensor }))
    }

    /// x̄ and `d = N((x_r − x̄)/σ_r)` of every remapped track, after the replan.
    fn retain(&self, runs: &[BranchRun]) -> Result<Vec<Vec<Option<Retained>>>> {
        let mut out = Vec::new();
        for run in runs {
            let b = run.branch;
            let r = self.profile.branch[b].retain_stage;
            let mut tracks = Vec::new();
            for k in 0..run.states.len() {
                let layout = &self.layouts[b][k];
                if !layout.remap {
                    tracks.push(None);
                    continue;
                }
                let x_bar = run.solvers[k].sample(&run.states[k]).during("sample for TR")?;
                let x_r = run.captured[k].as_ref().ok_or_else(|| {
                    EngineError::Usage(format!("branch {b} track {k}: the trajectory never entered retain stage {r}"))
                })?;
                let sigma_r = run.solvers[k].schedule().sigma(r).during("σ_r")?;
                tracks.push(Some(trajectory_remap::retain(x_r, &x_bar, sigma_r, layout).during("TR retain")?));
            }
            out.push(tracks);
        }
        Ok(out)
    }

    /// Runs the anticipatory prefix of the next replan under the predicted observation
    /// `forecast` (or the model's own forecast ψ when `None`). Does nothing if the machine
    /// skipped the prefix (κ = κ_max, OR off).
    pub fn anticipate(&mut self, forecast: Option<Observation>) -> Result<()> {
        if self.machine.phase() != Phase::PrefixRunning {
            return Ok(());
        }
        let predicted = match forecast {
            Some(o) => Some(o),
            None => self.model_forecast()?,
        };
        let Some(predicted) = predicted else {
            self.machine.prefix_ended(PrefixOutcome::NoForecast)?;
            self.drain_trace();
            return Ok(());
        };
        let (cond, encode_ms) = self.timed("condition (predicted)", |m| m.condition(&predicted))?;
        let mut tally = std::mem::take(&mut self.next);
        tally.anticipatory_encode_ms += encode_ms;
        tally.prefix_started = true;
        let _ = self.clock.take();
        let outcome = self.run_prefix(predicted, cond, Ctx::anticipatory(self.machine.replan()), &mut tally);
        tally.gpu_anticipatory.add(&self.clock.take());
        let result = match outcome {
            Ok(prefix) => {
                self.prefix = Some(prefix);
                self.machine.prefix_ended(PrefixOutcome::Retained).map_err(EngineError::from)
            }
            Err(Halt::NonFinite(event)) => {
                let source = event.source;
                self.note_non_finite(event, &mut tally);
                self.drop_state();
                self.machine.prefix_ended(PrefixOutcome::Failed(source)).map_err(EngineError::from)
            }
            Err(Halt::Error(e)) => Err(e),
        };
        self.next = tally;
        self.drain_trace();
        result
    }

    /// ψ of the last replan, its host time counted in the next replan's record.
    fn model_forecast(&mut self) -> Result<Option<Observation>> {
        let Some(last) = &self.last else {
            return Ok(None);
        };
        let (predicted, forecast_ms) =
            self.timed("forecast", |m| m.forecast(&last.samples, &last.cond, &last.observation))?;
        self.next.anticipatory_forecast_ms += forecast_ms;
        Ok(predicted)
    }

    /// The native replan of `observation` with the noise of replan `replan`: every stage from
    /// fresh noise, all layers, no retained state touched, untimed and uncounted (the
    /// reference for `action_rmse_vs_native`).
    pub fn native_actions(&mut self, observation: &Observation, replan: usize) -> Result<ActionChunk> {
        let mut cond = self.model.condition(observation).map_err(|e| self.model_err("condition", e))?;
        let ctx = Ctx::reference(replan);
        let mut tally = Tally::new(self.branches());
        let outcome =
            self.run_fresh(&mut cond, ctx, &mut tally).and_then(|runs| self.read_out(&runs, &cond, ctx, &mut tally));
        match outcome {
            Ok((_, actions)) => Ok(actions),
            Err(Halt::Error(e)) => Err(e),
            Err(Halt::NonFinite(event)) => Err(EngineError::Unrecoverable { replan, event }),
        }
    }
}
