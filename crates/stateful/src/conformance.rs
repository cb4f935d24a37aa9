//! The conformance checks every model adapter runs on its small golden config, in its own
//! tests: a recorded closed-loop episode in the [`SyntheticEnv`], native equality when every
//! mechanism declines, the layer-evaluation accounting identity, and (feature `faults`) the
//! non-finite fallback.
//!
//! They are assertions: a violation panics with the replan it happened in.

use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use candle_core::Tensor;
use wamachine_core::Hidden;
use wamachine_solver::Solver;

use crate::episode::{Episode, EpisodeConfig, Execution, Forecast, Recording};
use crate::error::ModelResult;
use crate::metrics::{native_layer_evals_per_replan, predicted_layer_evals, EpisodeReport, ReplanPath};
use crate::model::{BranchSample, ModelSpec, Observation, ScoreInput, StepInput, WamModel};
use crate::profile::Profile;
#[cfg(feature = "faults")]
use crate::safety::{Fault, NonFiniteSource};
use crate::synthetic::{SyntheticConfig, SyntheticEnv};
use crate::Engine;

/// Overrides under which the stateful engine must reproduce native inference bit for bit:
/// TR off (fresh native noise), every prefix rejected, every RR gate rejected.
pub const EVERYTHING_REJECTS: [&str; 3] = ["mechanisms.tr=false", "or.force=reject", "rr.force=reject"];

/// The episode every check runs: `seed` and `episode` select the replan noise.
#[derive(Clone, Copy, Debug)]
pub struct Harness {
    pub seed: u64,
    pub episode: u64,
}

impl Harness {
    /// One episode of `model` under `profile` for `horizon` replans (concurrent prefixes,
    /// forecasts from the environment); what the environment saw and executed is recorded.
    pub fn record<M: WamModel>(
        &self,
        model: M,
        profile: Profile,
        horizon: usize,
        compare_native: bool,
    ) -> (EpisodeReport, Recording<SyntheticEnv>) {
        self.run(Engine::new(model, profile).expect("profile fits the model"), horizon, compare_native)
    }

    fn run<M: WamModel>(
        &self,
        engine: Engine<M>,
        horizon: usize,
        compare_native: bool,
    ) -> (EpisodeReport, Recording<SyntheticEnv>) {
        let mut env = SyntheticConfig::for_model(engine.model().spec());
        env.horizon = horizon;
        let mut rec = Recording::new(SyntheticEnv::new(env));
        let config = EpisodeConfig {
            episode: self.episode,
            seed: self.seed,
            execution: Execution::Concurrent,
            forecast: Forecast::Source,
            compare_native,
            max_replans: usize::MAX,
        };
        let (_, report) = Episode::run(engine, &mut rec, config).expect("episode runs");
        (report, rec)
    }

    /// Under [`EVERYTHING_REJECTS`] every executed chunk equals `native(observation, replan)`
    /// bit for bit, every replan after the first rejected its prefix, and the RR gates ran.
    pub fn assert_native_when_everything_rejects<M: WamModel>(
        &self,
        model: M,
        mut profile: Profile,
        horizon: usize,
        native: impl Fn(&Observation, usize) -> Vec<f32>,
    ) -> EpisodeReport {
        profile.apply_overrides(EVERYTHING_REJECTS).expect("valid overrides");
        let (report, rec) = self.record(model, profile, horizon, false);
        assert_eq!(rec.executed.len(), horizon);
        for (t, (obs, got)) in rec.observations.iter().zip(&rec.executed).enumerate() {
            assert_eq!(got, &native(obs, t), "replan {t}");
        }
        assert!(report.records[1..].iter().all(|r| r.path == ReplanPath::RejectedPrefix));
        assert!(report.records.iter().map(|r| r.rr_attempts()).sum::<usize>() > 0, "no RR gate ran");
        report
    }

    /// With everything on: the reported layer evaluations equal the prediction from the
    /// profile's step table and the observed acceptances, and drop below native; some prefix
    /// was accepted; actions are finite and compared with native. Returns the report and the
    /// native layer evaluations per replan.
    pub fn assert_layer_accounting<M: WamModel>(
        &self,
        model: M,
        profile: Profile,
        horizon: usize,
    ) -> (EpisodeReport, f64) {
        let spec = model.spec().clone();
        let (report, rec) = self.record(model, profile.clone(), horizon, true);
        let recs = &report.records;
        let reported: usize = recs.iter().map(|r| r.layer_evals).sum();
        assert_eq!(Some(reported), predicted_layer_evals(&profile, &spec, recs), "{}", spec.id);
        let m = report.mode_report();
        let native = native_layer_evals_per_replan(&profile, &spec) as f64;
        assert!(m.layer_evals_per_replan < native, "{}: {} vs native {native}", spec.id, m.layer_evals_per_replan);
        assert!(recs.iter().any(|r| r.path == ReplanPath::AcceptedPrefix), "{}: no prefix accepted", spec.id);
        assert!(rec.executed.iter().flatten().all(|v| v.is_finite()));
        assert!(m.action_rmse_vs_native.is_some_and(f64::is_finite));
        println!("{} (golden config): native {native} layer evals/replan; {}", spec.id, m.to_json());
        (report, native)
    }

    /// The layer evaluations the engine reports are the ones it ran: the layers of every
    /// `blocks` call plus the prepare layers of every `prepare_branch`, counted by a wrapper
    /// around the model, equal the reported total (no native comparison, so every call is
    /// timed work). Returns the reported layer evaluations per replan.
    pub fn assert_reported_layers_were_run<M: WamModel>(&self, model: M, profile: Profile, horizon: usize) -> f64 {
        let counting = Counting { inner: model, layers: Arc::default() };
        let layers = counting.layers.clone();
        let (report, _) = self.record(counting, profile, horizon, false);
        let reported: usize = report.records.iter().map(|r| r.layer_evals).sum();
        assert_eq!(layers.load(Ordering::Relaxed), reported, "layers run vs layers reported");
        report.mode_report().layer_evals_per_replan
    }

    /// With `faults` injected: exactly the `expected` non-finite events are detected, each of
    /// those replans falls back to native (its chunk equals `native`), and every executed
    /// action is finite.
    #[cfg(feature = "faults")]
    pub fn assert_fallbacks<M: WamModel>(
        &self,
        model: M,
        profile: Profile,
        horizon: usize,
        faults: &[Fault],
        expected: &[(usize, NonFiniteSource)],
        native: impl Fn(&Observation, usize) -> Vec<f32>,
    ) {
        let mut engine = Engine::new(model, profile).expect("profile fits the model");
        for f in faults {
            engine.inject(*f);
        }
        let (report, rec) = self.run(engine, horizon, false);
        let events: Vec<(usize, NonFiniteSource)> =
            report.records.iter().flat_map(|r| r.non_finite.iter().map(|e| (e.replan, e.source))).collect();
        assert_eq!(events, expected);
        for &(t, _) in expected {
            assert_eq!(report.records[t].path, ReplanPath::Fallback, "replan {t}");
            assert_eq!(rec.executed[t], native(&rec.observations[t], t), "replan {t}");
        }
        assert!(rec.executed.iter().flatten().all(|v| v.is_finite()));
    }
}

/// A model that counts the layers it runs: those of every `blocks` call and the prepare layers
/// of every `prepare_branch` ([`Harness::assert_reported_layers_were_run`]).
struct Counting<M> {
    inner: M,
    layers: Arc<AtomicUsize>,
}

impl<M: WamModel> WamModel for Counting<M> {
    type Condition = M::Condition;
    type StepCtx = M::StepCtx;

    fn spec(&self) -> &ModelSpec {
        self.inner.spec()
    }
    fn condition(&self, observation: &Observation) -> ModelResult<M::Condition> {
        self.inner.condition(observation)
    }
    fn solver(&self, branch: usize, track: usize, cond: &M::Condition) -> ModelResult<Box<dyn Solver>> {
        self.inner.solver(branch, track, cond)
    }
    fn fresh_latent(&self, branch: usize, track: usize, eps: &Tensor, sigma: f64) -> ModelResult<Tensor> {
        self.inner.fresh_latent(branch, track, eps, sigma)
    }
    fn prepare_branch(&self, branch: usize, cond: &mut M::Condition, earlier: &[BranchSample]) -> ModelResult<()> {
        self.layers.fetch_add(self.spec().branches[branch].prepare_layers, Ordering::Relaxed);
        self.inner.prepare_branch(branch, cond, earlier)
    }
    fn embed(&self, branch: usize, input: &StepInput, cond: &M::Condition) -> ModelResult<(Hidden, M::StepCtx)> {
        self.inner.embed(branch, input, cond)
    }
    fn blocks(
        &self,
        branch: usize,
        h: Hidden,
        layers: Range<usize>,
        ctx: &M::StepCtx,
        cond: &M::Condition,
    ) -> ModelResult<Hidden> {
        self.layers.fetch_add(layers.len(), Ordering::Relaxed);
        self.inner.blocks(branch, h, layers, ctx, cond)
    }
    fn output(
        &self,
        branch: usize,
        h: Hidden,
        ctx: &M::StepCtx,
        input: &StepInput,
        cond: &M::Condition,
    ) -> ModelResult<Vec<Tensor>> {
        self.inner.output(branch, h, ctx, input, cond)
    }
    fn readout(&self, samples: &[BranchSample], cond: &M::Condition) -> ModelResult<Tensor> {
        self.inner.readout(samples, cond)
    }
    fn forecast(
        &self,
        samples: &[BranchSample],
        cond: &M::Condition,
        current: &Observation,
    ) -> ModelResult<Option<Observation>> {
        self.inner.forecast(samples, cond, current)
    }
    fn score_inputs(&self, predicted: &Observation, real: &Observation) -> ModelResult<Vec<ScoreInput>> {
        self.inner.score_inputs(predicted, real)
    }
}
