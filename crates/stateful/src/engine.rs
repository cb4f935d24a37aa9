//! The engine: runs replans of a [`WamModel`] under a [`Profile`], composing Trajectory
//! Remapping, Observation Rebinding and Residual Rescaling through the [`ReplanMachine`].
//!
//! Call order within an episode: [`Engine::begin_episode`], then per control cycle
//! [`Engine::replan`] (real observation → actions) followed by [`Engine::anticipate`] (the
//! anticipatory prefix of the next replan, run while the actions execute), and finally
//! [`Engine::end_episode`]. [`crate::Episode`] drives this, synchronously or with the prefix on
//! a worker thread.
//!
//! Paths of a replan (per branch, steps from the profile's table):
//! - **first / fallback**: every stage from fresh noise `σ_0·ε` under the real condition;
//! - **refresh**: from the TR init at the entry stage b0 (stage 0 and fresh noise with TR off);
//! - **prefix**: from the same TR init under the predicted condition up to the rebinding stage
//!   `b0 + prefix`, retaining latent, solver history and layer state; accepted → every prefix
//!   branch is resumed under the real condition (the post-step hook rebinds, e.g. frame 0) and
//!   finished, later branches run from the TR init; rejected → refresh.

use std::ops::Range;

use candle_core::{DType, Tensor};
use wamachine_core::{Hidden, Segment};
use wamachine_solver::{History, Solver, SolverError, SolverState};

use crate::error::{During, EngineError, Result};
use crate::machine::{
    Decision, PathKind, PrefixOutcome, RefreshReason, ReplanMachine, ReplanStart, RrDecision, TraceEvent, Verdict,
};
use crate::metrics::{
    add_by_branch, BranchCounters, DitClock, ReplanPath, ReplanRecord, SpanKind, SpanTimes, WallClock,
};
use crate::model::{BranchSample, Observation, StepInput, TrackInput, WamModel};
use crate::noise::{forced_verdict, replan_noise};
use crate::observation_rebind::{consistency, OrGate};
use crate::profile::{Profile, ProfileError};
use crate::residual_rescale::{gate_read, hidden_flag, reuse, LayerState, RrGate, StreamGate};
use crate::safety::{
    finite_flags, nan_like, During as FaultPhase, Fault, FaultTarget, NonFiniteEvent, NonFiniteSource,
};
use crate::trajectory_remap::{self, Retained, TrackLayout};

const SALT_OR: u64 = 0x4f52;
const SALT_RR: u64 = 0x5252;

/// The action chunk of a replan: the device tensor and its host copy (the one action read).
#[derive(Clone, Debug)]
pub struct ActionChunk {
    pub replan: usize,
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
    pub tensor: Tensor,
}

/// What a replan returns.
#[derive(Clone, Debug)]
pub struct ReplanOutput {
    pub actions: ActionChunk,
    pub record: ReplanRecord,
}

/// Why a step sequence stopped early.
enum Halt {
    NonFinite(NonFiniteEvent),
    Error(EngineError),
}

impl From<EngineError> for Halt {
    fn from(e: EngineError) -> Self {
        Halt::Error(e)
    }
}

type Step<T> = std::result::Result<T, Halt>;

/// Counters of the replan being built (its prefix included).
#[derive(Clone, Debug, Default)]
struct Tally {
    branches: Vec<BranchCounters>,
    host_reads: usize,
    /// DiT time of the prefix (and of a failed prefix's work).
    gpu_anticipatory: SpanTimes,
    non_finite: Vec<NonFiniteEvent>,
    prefix_started: bool,
}

impl Tally {
    fn new(branches: usize) -> Self {
        Self { branches: vec![BranchCounters::default(); branches], ..Default::default() }
    }
}

/// Which work a step sequence belongs to.
#[derive(Clone, Copy, Debug)]
struct Ctx {
    replan: usize,
    anticipatory: bool,
    /// An untimed, uncounted native reference run (no faults, no trace).
    reference: bool,
}

/// The initial latents of one replan (per branch, per track) and their stages.
#[derive(Clone, Debug)]
struct ReplanInit {
    latents: Vec<Vec<Tensor>>,
    stages: Vec<usize>,
}

/// One branch trajectory in progress.
struct BranchRun {
    branch: usize,
    path: PathKind,
    solvers: Vec<Box<dyn Solver>>,
    states: Vec<SolverState>,
    layer: Option<LayerState>,
    /// x_r per track, once the trajectory entered the retain stage.
    captured: Vec<Option<Tensor>>,
    rr: bool,
}

impl BranchRun {
    fn stage(&self) -> usize {
        self.states[0].stage()
    }
}

/// The retained anticipatory prefix of the next replan.
struct PrefixRun {
    predicted: Observation,
    init: ReplanInit,
    runs: Vec<BranchRun>,
}

/// What the model's forecast ψ needs from the last replan.
struct LastReplan<C> {
    cond: C,
    samples: Vec<BranchSample>,
    observation: Observation,
}

/// The stateful engine of one model.
pub struct Engine<M: WamModel> {
    model: M,
    profile: Profile,
    layouts: Vec<Vec<TrackLayout>>,
    gate: RrGate,
    clock: Box<dyn DitClock>,
    seed: u64,
    episode: u64,
    machine: ReplanMachine,
    retained: Option<Vec<Vec<Option<Retained>>>>,
    prefix: Option<PrefixRun>,
    next: Tally,
    last: Option<LastReplan<M::Condition>>,
    faults: Vec<Fault>,
    records: Vec<ReplanRecord>,
    trace: Vec<TraceEvent>,
}

/// Checks a profile against a model and resolves the TR layouts.
pub fn bind_profile(profile: &Profile, spec: &crate::ModelSpec) -> Result<Vec<Vec<TrackLayout>>> {
    profile.validate()?;
    let mismatch = |reason: String| EngineError::Mismatch { model: spec.id.clone(), reason };
    let names = |v: Vec<&str>| v.join(", ");
    if profile.branch.len() != spec.branches.len()
        || profile.branch.iter().zip(&spec.branches).any(|(p, s)| p.name != s.name)
    {
        return Err(mismatch(format!(
            "profile branches [{}] vs model branches [{}]",
            names(profile.branch.iter().map(|b| b.name.as_str()).collect()),
            names(spec.branches.iter().map(|b| b.name.as_str()).collect())
        )));
    }
    let mut layouts = Vec::new();
    for (bp, bs) in profile.branch.iter().zip(&spec.branches) {
        let f = |name: &str| format!("profile.branch[{}].{name}", bp.name);
        if bp.split.l != bs.num_layers {
            return Err(ProfileError::new(
                f("split"),
                format!("L = {} but the model has {} layers", bp.split.l, bs.num_layers),
            )
            .into());
        }
        if bp.stages != bs.num_stages {
            return Err(ProfileError::new(
                f("stages"),
                format!("{} but the model has {} stages", bp.stages, bs.num_stages),
            )
            .into());
        }
        if bp.track.len() != bs.tracks.len() || bp.track.iter().zip(&bs.tracks).any(|(p, s)| p.name != s.name) {
            return Err(mismatch(format!(
                "branch `{}`: profile tracks [{}] vs model tracks [{}]",
                bp.name,
                names(bp.track.iter().map(|t| t.name.as_str()).collect()),
                names(bs.tracks.iter().map(|t| t.name.as_str()).collect())
            )));
        }
        let mut tracks = Vec::new();
        for (tp, ts) in bp.track.iter().zip(&bs.tracks) {
            if ts.time_axis >= ts.shape.len() {
                return Err(mismatch(format!(
                    "track `{}`: time axis {} of shape {:?}",
                    ts.name, ts.time_axis, ts.shape
                )));
            }
            let scope = tp
                .scope
                .resolve(ts.slots())
                .map_err(|m| ProfileError::new(format!("profile.branch[{}].track[{}].scope", bp.name, tp.name), m))?;
            tracks.push(TrackLayout {
                time_axis: ts.time_axis,
                slots: ts.slots(),
                scope,
                shift: tp.shift,
                remap: tp.remap,
            });
        }
        layouts.push(tracks);
    }
    if profile.mechanisms.or && !profile.has_prefix() {
        return Err(ProfileError::new("profile.mechanisms.or", "OR is on but no branch has prefix steps").into());
    }
    Ok(layouts)
}

impl<M: WamModel> Engine<M> {
    /// An engine with a wall-clock DiT timer.
    pub fn new(model: M, profile: Profile) -> Result<Self> {
        let layouts = bind_profile(&profile, model.spec())?;
        let n = model.spec().branches.len();
        let machine = Self::machine_for(&profile);
        Ok(Self {
            gate: RrGate::from(&profile.rr),
            model,
            profile,
            layouts,
            clock: Box::new(WallClock::default()),
            seed: 0,
            episode: 0,
            machine,
            retained: None,
            prefix: None,
            next: Tally::new(n),
            last: None,
            faults: Vec::new(),
            records: Vec::new(),
            trace: Vec::new(),
        })
    }

    fn machine_for(profile: &Profile) -> ReplanMachine {
        ReplanMachine::new(
            OrGate { tau: profile.or.tau, kappa_max: profile.or.kappa_max },
            profile.mechanisms.or,
            profile.or.kappa_reset,
        )
    }

    /// Replaces the DiT clock (e.g. CUDA events).
    pub fn with_clock(mut self, clock: Box<dyn DitClock>) -> Self {
        self.clock = clock;
        self
    }

    pub fn model(&self) -> &M {
        &self.model
    }

    pub fn into_model(self) -> M {
        self.model
    }

    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// Replaces the profile (between episodes).
    pub fn set_profile(&mut self, profile: Profile) -> Result<()> {
        self.layouts = bind_profile(&profile, self.model.spec())?;
        self.gate = RrGate::from(&profile.rr);
        self.profile = profile;
        self.machine = Self::machine_for(&self.profile);
        Ok(())
    }

    /// The replan protocol's state.
    pub fn machine(&self) -> &ReplanMachine {
        &self.machine
    }

    /// Schedules one-shot NaN injections (tests).
    pub fn inject(&mut self, fault: Fault) {
        self.faults.push(fault);
    }

    /// Starts an episode: drops all retained state; `seed` and `episode` select the noise.
    pub fn begin_episode(&mut self, episode: u64, seed: u64) {
        self.episode = episode;
        self.seed = seed;
        self.machine = Self::machine_for(&self.profile);
        self.retained = None;
        self.prefix = None;
        self.next = Tally::new(self.model.spec().branches.len());
        self.last = None;
        self.records.clear();
        self.trace.clear();
        let _ = self.clock.take();
    }

    /// Ends the episode: a prefix nobody consumed is added to the last replan's record.
    pub fn end_episode(&mut self) -> (Vec<ReplanRecord>, Vec<TraceEvent>) {
        let pending = std::mem::replace(&mut self.next, Tally::new(self.model.spec().branches.len()));
        if let Some(last) = self.records.last_mut() {
            let unconsumed = &pending.gpu_anticipatory;
            last.gpu_ms += unconsumed.total_ms;
            last.gpu_ms_anticipatory += unconsumed.total_ms;
            add_by_branch(&mut last.gpu_ms_step_by_branch, &unconsumed.step_ms);
            add_by_branch(&mut last.gpu_ms_prepare_by_branch, &unconsumed.prepare_ms);
            last.host_reads += pending.host_reads;
            for (c, p) in last.branches.iter_mut().zip(&pending.branches) {
                add_counters(c, p);
            }
            last.layer_evals = last.branches.iter().map(|b| b.layer_evals()).sum();
            last.non_finite.extend(pending.non_finite);
            last.unconsumed_prefix = pending.prefix_started;
        }
        self.prefix = None;
        self.trace.extend(self.machine.drain_trace());
        (std::mem::take(&mut self.records), std::mem::take(&mut self.trace))
    }

    /// Records so far in this episode.
    pub fn records(&self) -> &[ReplanRecord] {
        &self.records
    }

    fn model_err(&self, during: &str, e: crate::ModelError) -> EngineError {
        EngineError::Model { model: self.model.spec().id.clone(), during: during.to_string(), source: e }
    }

    fn take_fault(&mut self, replan: usize, matches: impl Fn(&FaultTarget) -> bool) -> bool {
        match self.faults.iter().position(|f| f.replan == replan && matches(&f.target)) {
            Some(i) => {
                self.faults.remove(i);
                true
            }
            None => false,
        }
    }

    fn note_non_finite(&mut self, event: NonFiniteEvent, tally: &mut Tally) {
        tracing::warn!(model = %self.model.spec().id, "{event}: falling back to fresh noise");
        self.machine.record(event.replan, Decision::NonFinite(event.clone()));
        tally.non_finite.push(event);
    }

    fn drop_state(&mut self) {
        self.retained = None;
        self.prefix = None;
    }

    // ---------------------------------------------------------------- the replan

    /// One replan on the real observation: decides the path (first, continue the prefix,
    /// refresh), runs it, and returns the action chunk. Never returns a non-finite action.
    pub fn replan(&mut self, observation: &Observation) -> Result<ReplanOutput> {
        if self.machine.phase() == crate::Phase::PrefixRunning {
            // `anticipate` was not called: the next replan has no prefix.
            self.machine.prefix_ended(PrefixOutcome::NoForecast)?;
        }
        let t = self.machine.replan();
        let nb = self.model.spec().branches.len();
        let mut tally = std::mem::replace(&mut self.next, Tally::new(nb));
        let mut cond = self.model.condition(observation).map_err(|e| self.model_err("condition", e))?;

        let (score, forced) = if self.machine.prefix_ready() {
            let prefix =
                self.prefix.as_ref().ok_or_else(|| EngineError::Usage("a ready prefix without state".into()))?;
            let inputs = self
                .model
                .score_inputs(&prefix.predicted, observation)
                .map_err(|e| self.model_err("score inputs", e))?;
            let c = consistency(&inputs, &self.profile.or.component)?;
            tally.host_reads += 1;
            (Some(c), forced_verdict(self.profile.or.force, &[self.seed, self.episode, t as u64, SALT_OR]))
        } else {
            (None, None)
        };
        let or_score = score.as_ref().map(|c| c.score);
        let start = self.machine.observe(score, forced)?;
        let prefix = self.prefix.take();
        let mut path = match start {
            ReplanStart::First => ReplanPath::First,
            ReplanStart::Continue => ReplanPath::AcceptedPrefix,
            ReplanStart::Refresh(RefreshReason::Rejected) => ReplanPath::RejectedPrefix,
            ReplanStart::Refresh(RefreshReason::KappaLimit) => ReplanPath::ForcedRefresh,
            ReplanStart::Refresh(RefreshReason::NonFinite(_)) => ReplanPath::Fallback,
            ReplanStart::Refresh(_) => ReplanPath::Refresh,
        };
        if path == ReplanPath::Fallback {
            self.drop_state();
        }
        let ctx = Ctx { replan: t, anticipatory: false, reference: false };

        let mut attempt = Some((start, prefix));
        let (runs, samples, actions) = loop {
            let outcome = match attempt.take() {
                Some((ReplanStart::Continue, Some(prefix))) => self.run_continue(prefix, &mut cond, ctx, &mut tally),
                Some((ReplanStart::Continue, None)) => {
                    return Err(EngineError::Usage("an accepted prefix without state".into()));
                }
                Some((ReplanStart::Refresh(r), prefix)) if !matches!(r, RefreshReason::NonFinite(_)) => {
                    let init = prefix.map(|p| p.init);
                    self.run_refresh(init, &mut cond, ctx, &mut tally)
                }
                // First replan, fallback after a failed prefix, or after a detection below.
                _ => self.run_fresh(&mut cond, ctx, &mut tally),
            };
            let outcome = outcome.and_then(|runs| {
                let samples = self.samples(&runs)?;
                let actions = self.read_actions(&samples, &cond, ctx, &mut tally)?;
                Ok((runs, samples, actions))
            });
            match outcome {
                Ok(done) => break done,
                Err(Halt::Error(e)) => return Err(e),
                Err(Halt::NonFinite(event)) => {
                    self.note_non_finite(event.clone(), &mut tally);
                    // Refused when this replan already is the fresh-noise fallback.
                    if self.machine.non_finite(event.source).is_err() {
                        self.trace.extend(self.machine.drain_trace());
                        return Err(EngineError::Unrecoverable { replan: t, event });
                    }
                    self.drop_state();
                    path = ReplanPath::Fallback;
                }
            }
        };

        self.retained = if self.profile.mechanisms.tr { Some(self.retain(&runs, t)?) } else { None };
        self.last = Some(LastReplan { cond, samples, observation: observation.clone() });

        let foreground = self.clock.take();
        let gpu_ms_foreground = foreground.total_ms;
        let mut times = foreground.with_branches(nb);
        times.add(&tally.gpu_anticipatory);
        let layer_evals = tally.branches.iter().map(|b| b.layer_evals()).sum();
        let record = ReplanRecord {
            replan: t,
            path,
            gpu_ms: times.total_ms,
            gpu_ms_foreground,
            gpu_ms_anticipatory: tally.gpu_anticipatory.total_ms,
            gpu_ms_step_by_branch: times.step_ms,
            gpu_ms_prepare_by_branch: times.prepare_ms,
            o2a_ms: None,
            layer_evals,
            branches: tally.branches,
            prefix_started: tally.prefix_started,
            prefix_used: path == ReplanPath::AcceptedPrefix,
            or_score,
            kappa: self.machine.kappa(),
            host_reads: tally.host_reads,
            non_finite: tally.non_finite,
            action_rmse_vs_native: None,
            unconsumed_prefix: false,
        };
        self.records.push(record.clone());
        self.machine.actions_emitted()?;
        self.trace.extend(self.machine.drain_trace());
        Ok(ReplanOutput { actions, record })
    }

    /// Runs the anticipatory prefix of the next replan under the predicted observation
    /// `forecast` (or the model's own forecast ψ when `None`). Does nothing if the machine
    /// skipped the prefix (κ = κ_max, OR off).
    pub fn anticipate(&mut self, forecast: Option<Observation>) -> Result<()> {
        if self.machine.phase() != crate::Phase::PrefixRunning {
            return Ok(());
        }
        let t = self.machine.replan();
        let predicted = match forecast {
            Some(o) => Some(o),
            None => match &self.last {
                Some(last) => self
                    .model
                    .forecast(&last.samples, &last.cond, &last.observation)
                    .map_err(|e| self.model_err("forecast", e))?,
                None => None,
            },
        };
        let Some(predicted) = predicted else {
            self.machine.prefix_ended(PrefixOutcome::NoForecast)?;
            self.trace.extend(self.machine.drain_trace());
            return Ok(());
        };
        let cond = self.model.condition(&predicted).map_err(|e| self.model_err("condition (predicted)", e))?;
        let mut tally = std::mem::take(&mut self.next);
        tally.prefix_started = true;
        let _ = self.clock.take();
        let ctx = Ctx { replan: t, anticipatory: true, reference: false };
        let outcome = self.run_prefix(predicted, cond, ctx, &mut tally);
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
        self.trace.extend(self.machine.drain_trace());
        result
    }

    /// The native replan of `observation` with the noise of replan `replan`: every stage from
    /// fresh noise, all layers, no retained state touched, untimed and uncounted (the
    /// reference for `action_rmse_vs_native`).
    pub fn native_actions(&mut self, observation: &Observation, replan: usize) -> Result<ActionChunk> {
        let mut cond = self.model.condition(observation).map_err(|e| self.model_err("condition", e))?;
        let ctx = Ctx { replan, anticipatory: false, reference: true };
        let mut tally = Tally::new(self.model.spec().branches.len());
        let outcome = self.run_fresh(&mut cond, ctx, &mut tally).and_then(|runs| {
            let samples = self.samples(&runs)?;
            self.read_actions(&samples, &cond, ctx, &mut tally)
        });
        match outcome {
            Ok(a) => Ok(a),
            Err(Halt::Error(e)) => Err(e),
            Err(Halt::NonFinite(event)) => Err(EngineError::Unrecoverable { replan, event }),
        }
    }

    // ---------------------------------------------------------------- paths

    fn run_prefix(
        &mut self,
        predicted: Observation,
        mut cond: M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<PrefixRun> {
        let fresh = !self.profile.mechanisms.tr;
        let init = self.make_init(&cond, ctx, tally, fresh)?;
        let mut runs: Vec<BranchRun> = Vec::new();
        let mut samples = Vec::new();
        for b in 0..self.profile.branch.len() {
            let bp = &self.profile.branch[b];
            if bp.steps.prefix == 0 {
                break;
            }
            let (rebind, stages) = (bp.rebind_stage(), bp.stages);
            self.prepare(b, &mut cond, &samples, ctx, tally)?;
            let mut run = self.start_run(b, PathKind::Prefix, &cond, &init, ctx)?;
            self.advance(&mut run, &cond, rebind, ctx, tally)?;
            if run.stage() == stages {
                samples.push(self.sample(&run)?);
            }
            runs.push(run);
        }
        for run in &mut runs {
            for k in 0..run.states.len() {
                let b = run.branch;
                if self.take_fault(ctx.replan, |f| *f == FaultTarget::SolverHistory { branch: b, track: k }) {
                    run.states[k] = corrupt_state(&run.states[k]).during("fault injection")?;
                }
            }
        }
        Ok(PrefixRun { predicted, init, runs })
    }

    /// Accepted prefix: check the retained states, rebind every prefix branch to the real
    /// condition, finish it, then run the remaining branches from the TR init.
    fn run_continue(
        &mut self,
        prefix: PrefixRun,
        cond: &mut M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Vec<BranchRun>> {
        let PrefixRun { init, mut runs, .. } = prefix;
        self.check_retained_states(&runs, ctx, tally)?;
        let reset = self.profile.rr.reset_on_rebind;
        let mut samples = Vec::new();
        for run in &mut runs {
            let b = run.branch;
            let bp = &self.profile.branch[b];
            let (retain, stages) = (bp.retain_stage, bp.stages);
            for k in 0..run.states.len() {
                let solver = self.model.solver(b, k, cond).map_err(|e| self.model_err("solver", e))?;
                let state = solver.resume(run.states[k].clone()).during("resume at rebinding")?;
                if state.stage() == retain {
                    run.captured[k] = Some(state.latent().clone());
                }
                run.states[k] = state;
                run.solvers[k] = solver;
            }
            if reset {
                run.layer = None;
            }
            self.advance(run, cond, stages, ctx, tally)?;
            samples.push(self.sample(run)?);
        }
        self.finish_branches(runs, samples, cond, &init, PathKind::Prefix, ctx, tally)
    }

    fn run_refresh(
        &mut self,
        init: Option<ReplanInit>,
        cond: &mut M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Vec<BranchRun>> {
        let init = match init {
            Some(i) => i,
            None => self.make_init(cond, ctx, tally, !self.profile.mechanisms.tr)?,
        };
        self.finish_branches(Vec::new(), Vec::new(), cond, &init, PathKind::Refresh, ctx, tally)
    }

    /// Every stage from fresh noise (first replan, fallback, native reference).
    fn run_fresh(&mut self, cond: &mut M::Condition, ctx: Ctx, tally: &mut Tally) -> Step<Vec<BranchRun>> {
        let init = self.make_init(cond, ctx, tally, true)?;
        self.finish_branches(Vec::new(), Vec::new(), cond, &init, PathKind::First, ctx, tally)
    }

    /// Runs branches `runs.len()..` to the end from `init`, each after its `prepare_branch`.
    #[allow(clippy::too_many_arguments)]
    fn finish_branches(
        &mut self,
        mut runs: Vec<BranchRun>,
        mut samples: Vec<BranchSample>,
        cond: &mut M::Condition,
        init: &ReplanInit,
        path: PathKind,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Vec<BranchRun>> {
        for b in runs.len()..self.profile.branch.len() {
            self.prepare(b, cond, &samples, ctx, tally)?;
            let mut run = self.start_run(b, path, cond, init, ctx)?;
            let stages = self.profile.branch[b].stages;
            self.advance(&mut run, cond, stages, ctx, tally)?;
            samples.push(self.sample(&run)?);
            runs.push(run);
        }
        Ok(runs)
    }

    // ---------------------------------------------------------------- pieces

    /// The initial latents of replan `ctx.replan`: ε from its own generator for every track,
    /// then fresh `σ_0·ε` at stage 0 (`fresh`), or the TR init at the entry stage.
    fn make_init(&mut self, cond: &M::Condition, ctx: Ctx, tally: &mut Tally, fresh: bool) -> Step<ReplanInit> {
        let spec = self.model.spec();
        let mut noise = replan_noise(self.seed, self.episode, ctx.replan);
        let mut latents = Vec::new();
        let mut stages = Vec::new();
        let mut used: Vec<(usize, usize, NonFiniteSource, Tensor)> = Vec::new();
        for (b, bs) in spec.branches.iter().enumerate() {
            let stage = if fresh { 0 } else { self.profile.branch[b].entry_stage };
            let mut tracks = Vec::new();
            for (k, ts) in bs.tracks.iter().enumerate() {
                let eps = noise.standard_normal(ts.shape.as_slice(), &spec.device).during("noise")?;
                let solver = self.model.solver(b, k, cond).map_err(|e| self.model_err("solver", e))?;
                let sigma = solver.schedule().sigma(stage).during("σ of the entry stage")?;
                let fresh_latent =
                    self.model.fresh_latent(b, k, &eps, sigma).map_err(|e| self.model_err("fresh latent", e))?;
                let layout = &self.layouts[b][k];
                let retained = self.retained.as_ref().and_then(|r| r[b][k].as_ref());
                let latent = match retained {
                    Some(r) if !fresh && layout.remap => {
                        used.push((b, k, NonFiniteSource::Endpoint, r.endpoint.clone()));
                        used.push((b, k, NonFiniteSource::Direction, r.direction.clone()));
                        trajectory_remap::init(r, sigma, &fresh_latent, layout).during("TR init")?
                    }
                    _ => fresh_latent,
                };
                tracks.push(latent);
            }
            latents.push(tracks);
            stages.push(stage);
        }
        if !used.is_empty() {
            let refs: Vec<&Tensor> = used.iter().map(|u| &u.3).collect();
            let flags = finite_flags(&refs).during("finiteness of x̄, d")?;
            tally.host_reads += 1;
            if let Some(i) = flags.iter().position(|ok| !ok) {
                let (b, k, source, _) = used[i];
                return Err(Halt::NonFinite(self.event(source, ctx, Some(b), Some(k), Some(stages[b]))));
            }
        }
        Ok(ReplanInit { latents, stages })
    }

    fn event(
        &self,
        source: NonFiniteSource,
        ctx: Ctx,
        branch: Option<usize>,
        track: Option<usize>,
        stage: Option<usize>,
    ) -> NonFiniteEvent {
        NonFiniteEvent { source, replan: ctx.replan, branch, track, stage, anticipatory: ctx.anticipatory }
    }

    fn start_run(
        &mut self,
        b: usize,
        path: PathKind,
        cond: &M::Condition,
        init: &ReplanInit,
        ctx: Ctx,
    ) -> Step<BranchRun> {
        let bp = &self.profile.branch[b];
        let (retain, stages) = (bp.retain_stage, bp.stages);
        let rr = !ctx.reference && self.profile.mechanisms.rr && bp.rr_on(path);
        let n_tracks = self.layouts[b].len();
        let mut solvers = Vec::with_capacity(n_tracks);
        let mut states = Vec::with_capacity(n_tracks);
        let mut captured = Vec::with_capacity(n_tracks);
        for k in 0..n_tracks {
            let solver = self.model.solver(b, k, cond).map_err(|e| self.model_err("solver", e))?;
            if solver.schedule().num_stages() != stages {
                return Err(Halt::Error(EngineError::Mismatch {
                    model: self.model.spec().id.clone(),
                    reason: format!(
                        "branch {b} track {k}: the solver has {} stages, the profile {stages}",
                        solver.schedule().num_stages()
                    ),
                }));
            }
            let state = solver.start(&init.latents[b][k], init.stages[b]).during("solver start")?;
            captured.push((state.stage() == retain).then(|| state.latent().clone()));
            solvers.push(solver);
            states.push(state);
        }
        Ok(BranchRun { branch: b, path, solvers, states, layer: None, captured, rr })
    }

    fn prepare(
        &mut self,
        b: usize,
        cond: &mut M::Condition,
        earlier: &[BranchSample],
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<()> {
        if !ctx.reference {
            self.clock.begin(b, SpanKind::Prepare);
        }
        let r = self.model.prepare_branch(b, cond, earlier);
        if !ctx.reference {
            self.clock.end();
        }
        r.map_err(|e| self.model_err("prepare branch", e))?;
        let layers = self.model.spec().branches[b].prepare_layers;
        let c = &mut tally.branches[b];
        c.prepare_calls += 1;
        c.prepare_layers += layers;
        Ok(())
    }

    fn advance(
        &mut self,
        run: &mut BranchRun,
        cond: &M::Condition,
        until: usize,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<()> {
        while run.stage() < until {
            self.step(run, cond, ctx, tally)?;
        }
        Ok(())
    }

    fn sample(&self, run: &BranchRun) -> Step<BranchSample> {
        let tracks = run
            .solvers
            .iter()
            .zip(&run.states)
            .map(|(s, st)| s.sample(st))
            .collect::<std::result::Result<Vec<_>, _>>()
            .during("sample")?;
        Ok(BranchSample { tracks })
    }

    fn samples(&self, runs: &[BranchRun]) -> Step<Vec<BranchSample>> {
        runs.iter().map(|r| self.sample(r)).collect()
    }

    fn blocks(
        &self,
        b: usize,
        h: Hidden,
        layers: Range<usize>,
        sctx: &M::StepCtx,
        cond: &M::Condition,
    ) -> Step<Hidden> {
        self.model.blocks(b, h, layers, sctx, cond).map_err(|e| Halt::Error(self.model_err("blocks", e)))
    }

    /// One denoising step of a branch: embed, head + probe, RR gate, middle or reuse, tail,
    /// output, finiteness check, solver update.
    fn step(&mut self, run: &mut BranchRun, cond: &M::Condition, ctx: Ctx, tally: &mut Tally) -> Step<()> {
        let b = run.branch;
        let split = self.profile.branch[b].layer_split();
        let (retain, l) = (self.profile.branch[b].retain_stage, split.num_layers());
        let stage = run.stage();
        let tracks = run
            .solvers
            .iter()
            .zip(&run.states)
            .map(|(s, st)| {
                Ok(TrackInput {
                    latent: s.model_input(st)?,
                    sigma: s.schedule().sigma(stage)?,
                    time: s.schedule().time_input(stage)?,
                })
            })
            .collect::<std::result::Result<Vec<_>, SolverError>>()
            .during("model input")?;
        let input = StepInput { stage, tracks };
        let timed = !ctx.reference;

        if timed {
            self.clock.begin(b, SpanKind::Step);
        }
        let (h0, sctx) = self.model.embed(b, &input, cond).map_err(|e| self.model_err("embed", e))?;
        let mut new_layer: Option<LayerState> = None;
        let mut skipped = 0;
        let mut decision = None;
        let h_l = if run.rr {
            let h_q = self.blocks(b, h0, split.range(Segment::Head), &sctx, cond)?;
            let h_s = self.blocks(b, h_q.clone(), split.range(Segment::Probe), &sctx, cond)?;
            if timed {
                self.clock.end();
            }
            let p = h_s.sub(&h_q).during("probe residual")?;
            let reused = match &run.layer {
                None => {
                    decision = Some(RrDecision::Establish);
                    None
                }
                Some(state) => {
                    let read = gate_read(&p, state).during("RR gate")?;
                    tally.host_reads += 1;
                    if !read.retained_probe_finite() {
                        return Err(Halt::NonFinite(self.event(
                            NonFiniteSource::ProbeResidual,
                            ctx,
                            Some(b),
                            None,
                            Some(stage),
                        )));
                    }
                    if !read.middle_finite {
                        return Err(Halt::NonFinite(self.event(
                            NonFiniteSource::MiddleResidual,
                            ctx,
                            Some(b),
                            None,
                            Some(stage),
                        )));
                    }
                    if !read.current_probe_finite() {
                        return Err(Halt::NonFinite(self.event(
                            NonFiniteSource::Hidden,
                            ctx,
                            Some(b),
                            None,
                            Some(stage),
                        )));
                    }
                    let streams: Vec<StreamGate> =
                        p.names().zip(&read.grams).map(|(s, g)| self.gate.evaluate(s, *g)).collect();
                    let keys =
                        [self.seed, self.episode, ctx.replan as u64, b as u64, stage as u64, run.path as u64, SALT_RR];
                    let forced = forced_verdict(self.profile.rr.force, &keys);
                    let verdict = if forced.is_some() { Verdict::Forced } else { Verdict::Natural };
                    let accept = forced.unwrap_or_else(|| streams.iter().all(|g| g.passed));
                    let c = &mut tally.branches[b];
                    c.rr_attempts += 1;
                    if accept {
                        c.rr_accepts += 1;
                        skipped = split.skipped_on_reuse();
                        let h_e = reuse(&h_s, state, &streams).during("RR reuse")?;
                        decision = Some(RrDecision::Reuse { streams, verdict });
                        Some(h_e)
                    } else {
                        decision = Some(RrDecision::Recompute { streams, verdict });
                        None
                    }
                }
            };
            if timed {
                self.clock.begin(b, SpanKind::Step);
            }
            let h_e = match reused {
                Some(h_e) => h_e,
                None => {
                    let h_e = self.blocks(b, h_s.clone(), split.range(Segment::Middle), &sctx, cond)?;
                    let middle = h_e.sub(&h_s).during("middle residual")?;
                    new_layer = Some(LayerState { probe: p, middle });
                    h_e
                }
            };
            self.blocks(b, h_e, split.range(Segment::Tail), &sctx, cond)?
        } else {
            self.blocks(b, h0, 0..l, &sctx, cond)?
        };
        let mut outs = self.model.output(b, h_l, &sctx, &input, cond).map_err(|e| self.model_err("output", e))?;
        if timed {
            self.clock.end();
        }
        if outs.len() != run.states.len() {
            return Err(Halt::Error(EngineError::Mismatch {
                model: self.model.spec().id.clone(),
                reason: format!("branch {b}: output returned {} tensors for {} tracks", outs.len(), run.states.len()),
            }));
        }
        if !ctx.reference {
            let phase = if ctx.anticipatory { FaultPhase::Prefix } else { FaultPhase::Foreground };
            for (k, out) in outs.iter_mut().enumerate() {
                let target = FaultTarget::ModelOutput { branch: b, track: k, stage, during: phase };
                if self.take_fault(ctx.replan, |f| *f == target) {
                    *out = nan_like(out).during("fault injection")?;
                }
            }
        }

        // One read: every output, plus the layer state about to be stored.
        let mut checks: Vec<(NonFiniteSource, Option<usize>, Tensor)> =
            outs.iter().enumerate().map(|(k, o)| (NonFiniteSource::ModelOutput, Some(k), o.clone())).collect();
        if let Some(ls) = &new_layer {
            checks.push((NonFiniteSource::ProbeResidual, None, hidden_flag(&ls.probe).during("flag")?));
            checks.push((NonFiniteSource::MiddleResidual, None, hidden_flag(&ls.middle).during("flag")?));
        }
        let refs: Vec<&Tensor> = checks.iter().map(|c| &c.2).collect();
        let flags = finite_flags(&refs).during("finiteness of the step")?;
        tally.host_reads += 1;
        if let Some(i) = flags.iter().position(|ok| !ok) {
            let (source, track, _) = &checks[i];
            let source = if *source == NonFiniteSource::ModelOutput { *source } else { NonFiniteSource::Hidden };
            return Err(Halt::NonFinite(self.event(source, ctx, Some(b), *track, Some(stage))));
        }

        if let Some(mut ls) = new_layer {
            if !ctx.reference {
                let phase = if ctx.anticipatory { FaultPhase::Prefix } else { FaultPhase::Foreground };
                if self.take_fault(ctx.replan, |f| *f == FaultTarget::MiddleResidual { branch: b, during: phase }) {
                    ls.middle = ls.middle.map(|_, t| nan_like(t)).during("fault injection")?;
                }
                if self.take_fault(ctx.replan, |f| *f == FaultTarget::ProbeResidual { branch: b, during: phase }) {
                    ls.probe = ls.probe.map(|_, t| nan_like(t)).during("fault injection")?;
                }
            }
            run.layer = Some(ls);
        }
        if let Some(decision) = decision {
            if !ctx.reference {
                self.machine.record(
                    ctx.replan,
                    Decision::Residual { branch: b, stage, path: run.path, anticipatory: ctx.anticipatory, decision },
                );
            }
        }

        for (k, out) in outs.iter().enumerate() {
            let next = match run.solvers[k].step(&run.states[k], out) {
                Ok(s) => s,
                Err(SolverError::NonFinite { .. }) => {
                    return Err(Halt::NonFinite(self.event(
                        NonFiniteSource::ModelOutput,
                        ctx,
                        Some(b),
                        Some(k),
                        Some(stage),
                    )));
                }
                Err(e) => return Err(Halt::Error(EngineError::Solver { during: "step".into(), source: e })),
            };
            if next.stage() == retain {
                run.captured[k] = Some(next.latent().clone());
            }
            run.states[k] = next;
        }

        let c = &mut tally.branches[b];
        c.steps += 1;
        c.anticipatory_steps += usize::from(ctx.anticipatory);
        c.dense_layers += l;
        c.skipped_layers += skipped;
        Ok(())
    }

    /// Finiteness of retained prefix states (latent and history x0) before rebinding.
    fn check_retained_states(&mut self, runs: &[BranchRun], ctx: Ctx, tally: &mut Tally) -> Step<()> {
        let mut checks: Vec<(usize, usize, &Tensor)> = Vec::new();
        for run in runs {
            for (k, st) in run.states.iter().enumerate() {
                checks.push((run.branch, k, st.latent()));
                if let History::PrevX0 { x0, .. } = st.history() {
                    checks.push((run.branch, k, x0));
                }
            }
        }
        if checks.is_empty() {
            return Ok(());
        }
        let refs: Vec<&Tensor> = checks.iter().map(|c| c.2).collect();
        let flags = finite_flags(&refs).during("finiteness of the retained prefix")?;
        tally.host_reads += 1;
        if let Some(i) = flags.iter().position(|ok| !ok) {
            let (b, k, _) = checks[i];
            let stage = runs.iter().find(|r| r.branch == b).map(|r| r.stage());
            return Err(Halt::NonFinite(self.event(NonFiniteSource::SolverHistory, ctx, Some(b), Some(k), stage)));
        }
        Ok(())
    }

    /// The readout and its one host read; a non-finite entry halts the replan.
    fn read_actions(
        &mut self,
        samples: &[BranchSample],
        cond: &M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<ActionChunk> {
        let mut tensor = self.model.readout(samples, cond).map_err(|e| self.model_err("readout", e))?;
        if !ctx.reference && self.take_fault(ctx.replan, |f| *f == FaultTarget::Action) {
            tensor = nan_like(&tensor).during("fault injection")?;
        }
        let values = tensor
            .to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .during("action read")?;
        tally.host_reads += 1;
        if values.iter().any(|v| !v.is_finite()) {
            return Err(Halt::NonFinite(self.event(NonFiniteSource::Action, ctx, None, None, None)));
        }
        Ok(ActionChunk { replan: ctx.replan, shape: tensor.dims().to_vec(), values, tensor })
    }

    /// x̄ and d of every remapped track (after the replan; faults for x̄/d fire here).
    fn retain(&mut self, runs: &[BranchRun], t: usize) -> Result<Vec<Vec<Option<Retained>>>> {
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
                let mut retained = trajectory_remap::retain(x_r, &x_bar, sigma_r, layout).during("TR retain")?;
                if self.take_fault(t, |f| *f == FaultTarget::Endpoint { branch: b, track: k }) {
                    retained.endpoint = nan_like(&retained.endpoint).during("fault injection")?;
                }
                if self.take_fault(t, |f| *f == FaultTarget::Direction { branch: b, track: k }) {
                    retained.direction = nan_like(&retained.direction).during("fault injection")?;
                }
                tracks.push(Some(retained));
            }
            out.push(tracks);
        }
        Ok(out)
    }
}

fn add_counters(c: &mut BranchCounters, p: &BranchCounters) {
    c.steps += p.steps;
    c.anticipatory_steps += p.anticipatory_steps;
    c.dense_layers += p.dense_layers;
    c.skipped_layers += p.skipped_layers;
    c.rr_attempts += p.rr_attempts;
    c.rr_accepts += p.rr_accepts;
    c.prepare_calls += p.prepare_calls;
    c.prepare_layers += p.prepare_layers;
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
