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
//!
//! One replan reads top to bottom through `replan.rs` (observe, run the path with its
//! fallback, retain, record), `paths.rs` (the branch trajectories of each path) and `step.rs`
//! (one denoising step). `tally.rs` holds the counters of the replan being built, `bind.rs`
//! the profile check; `faults.rs` the test-only NaN injection (feature `faults`).
//!
//! The baseline accelerators of [`crate::baselines`] run on the same paths with the
//! mechanisms off, each through one file: `rti_dp.rs` (the warm-started path and the executed
//! actions), `rtc.rs` (the guided step and the executed actions), `vla_cache.rs` (token
//! selection and the layers with reused rows), `bac.rs` (the layers on a schedule, and the
//! calibration replan).

mod bac;
mod bind;
#[cfg(feature = "faults")]
mod faults;
mod paths;
mod replan;
mod rtc;
mod rti_dp;
mod step;
mod tally;
mod vla_cache;

use std::time::Instant;

use candle_core::Tensor;

pub use bind::bind_profile;

use crate::error::{During, EngineError, ModelResult, Result};
use crate::machine::{Decision, ReplanMachine, TraceEvent};
use crate::metrics::{DitClock, ReplanRecord, SpanKind, WallClock};
use crate::model::{BranchSample, Observation, WamModel};
use crate::noise::EpisodeKey;
use crate::observation_rebind::OrGate;
use crate::profile::Profile;
use crate::residual_rescale::RrGate;
#[cfg(feature = "faults")]
use crate::safety::Fault;
use crate::safety::{NonFiniteEvent, NonFiniteSource};
use crate::trajectory_remap::{Retained, TrackLayout};
pub use bac::LayerResiduals;
use paths::PrefixRun;
use rtc::RtcReference;
use tally::Tally;
use vla_cache::VlaState;

/// The action chunk of a replan: the device tensor and its host copy (the one action read).
#[derive(Clone, Debug)]
pub struct ActionChunk {
    pub replan: usize,
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
    pub tensor: Tensor,
}

impl ActionChunk {
    /// Row `i` of a `[horizon, action_dim]` chunk.
    pub fn row(&self, i: usize) -> &[f32] {
        let d = self.shape.get(1).copied().unwrap_or(self.values.len());
        &self.values[i * d..(i + 1) * d]
    }
}

/// What a replan returns.
#[derive(Clone, Debug)]
pub struct ReplanOutput {
    pub actions: ActionChunk,
    pub record: ReplanRecord,
}

/// The stateful engine of one model.
pub struct Engine<M: WamModel> {
    model: M,
    profile: Profile,
    layouts: Vec<Vec<TrackLayout>>,
    gate: RrGate,
    clock: Box<dyn DitClock>,
    key: EpisodeKey,
    machine: ReplanMachine,
    /// x̄ and d per branch and track (`None` for a track that is not remapped).
    retained: Option<Vec<Vec<Option<Retained>>>>,
    prefix: Option<PrefixRun>,
    /// The counters of the next replan, which its anticipatory prefix starts.
    next: Tally,
    last: Option<LastReplan<M::Condition>>,
    /// RTC's reference for the replan being run.
    rtc: Option<RtcReference>,
    /// VLA-Cache's token cache and selection.
    vla: VlaState,
    /// BAC's calibration replan: the residuals recorded so far.
    recording: Option<LayerResiduals>,
    #[cfg(feature = "faults")]
    faults: Vec<Fault>,
    records: Vec<ReplanRecord>,
    trace: Vec<TraceEvent>,
}

/// What the model's forecast ψ (and a baseline accelerator) needs from the last replan.
struct LastReplan<C> {
    cond: C,
    samples: Vec<BranchSample>,
    observation: Observation,
    /// The whole action chunk it planned (the executed part may be shorter).
    chunk: ActionChunk,
}

impl<M: WamModel> Engine<M> {
    /// An engine with a wall-clock DiT timer.
    pub fn new(model: M, profile: Profile) -> Result<Self> {
        let layouts = bind_profile(&profile, model.spec())?;
        let branches = model.spec().branches.len();
        Ok(Self {
            gate: RrGate::from(&profile.rr),
            machine: machine_for(&profile),
            model,
            profile,
            layouts,
            clock: Box::new(WallClock::default()),
            key: EpisodeKey::default(),
            retained: None,
            prefix: None,
            next: Tally::new(branches),
            last: None,
            rtc: None,
            vla: VlaState::default(),
            recording: None,
            #[cfg(feature = "faults")]
            faults: Vec::new(),
            records: Vec::new(),
            trace: Vec::new(),
        })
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
        self.machine = machine_for(&profile);
        self.profile = profile;
        Ok(())
    }

    /// The replan protocol's state.
    pub fn machine(&self) -> &ReplanMachine {
        &self.machine
    }

    /// Starts an episode: drops all retained state; `seed` and `episode` select the noise.
    pub fn begin_episode(&mut self, episode: u64, seed: u64) {
        self.key = EpisodeKey { seed, episode };
        self.machine = machine_for(&self.profile);
        self.retained = None;
        self.prefix = None;
        self.next = Tally::new(self.branches());
        self.last = None;
        self.rtc = None;
        self.vla = VlaState::default();
        self.records.clear();
        self.trace.clear();
        let _ = self.clock.take();
    }

    /// Ends the episode: a prefix nobody consumed is added to the last replan's record.
    pub fn end_episode(&mut self) -> (Vec<ReplanRecord>, Vec<TraceEvent>) {
        let pending = self.take_next();
        if let Some(last) = self.records.last_mut() {
            pending.add_unconsumed_to(last);
        }
        self.prefix = None;
        self.drain_trace();
        (std::mem::take(&mut self.records), std::mem::take(&mut self.trace))
    }

    /// Records so far in this episode.
    pub fn records(&self) -> &[ReplanRecord] {
        &self.records
    }

    fn branches(&self) -> usize {
        self.model.spec().branches.len()
    }

    /// The counters of the next replan, replaced by empty ones.
    fn take_next(&mut self) -> Tally {
        let empty = Tally::new(self.branches());
        std::mem::replace(&mut self.next, empty)
    }

    fn model_err(&self, during: &str, e: crate::ModelError) -> EngineError {
        EngineError::Model { model: self.model.spec().id.clone(), during: during.to_string(), source: e }
    }

    /// A host-side model stage (encoding, readout, ψ) and its host time in ms, the device
    /// synchronized after the call so that the time covers its device work.
    fn timed<T>(&self, during: &str, call: impl FnOnce(&M) -> ModelResult<T>) -> Result<(T, f64)> {
        let started = Instant::now();
        let value = call(&self.model).map_err(|e| self.model_err(during, e))?;
        self.model.spec().device.synchronize().during(during)?;
        Ok((value, started.elapsed().as_secs_f64() * 1e3))
    }

    /// Opens a DiT span (not for the untimed native reference).
    fn begin_span(&mut self, ctx: Ctx, branch: usize, kind: SpanKind) {
        if !ctx.reference {
            self.clock.begin(branch, kind);
        }
    }

    fn end_span(&mut self, ctx: Ctx) {
        if !ctx.reference {
            self.clock.end();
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

    fn drain_trace(&mut self) {
        self.trace.extend(self.machine.drain_trace());
    }
}

fn machine_for(profile: &Profile) -> ReplanMachine {
    ReplanMachine::new(
        OrGate { tau: profile.or.tau, kappa_max: profile.or.kappa_max },
        profile.mechanisms.or,
        profile.or.kappa_reset,
    )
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

/// Which work a step sequence belongs to.
#[derive(Clone, Copy, Debug)]
struct Ctx {
    replan: usize,
    anticipatory: bool,
    /// An untimed, uncounted native reference run (no faults, no trace).
    reference: bool,
}

impl Ctx {
    fn foreground(replan: usize) -> Self {
        Self { replan, anticipatory: false, reference: false }
    }

    fn anticipatory(replan: usize) -> Self {
        Self { replan, anticipatory: true, reference: false }
    }

    fn reference(replan: usize) -> Self {
        Self { replan, anticipatory: false, reference: true }
    }

    /// The halt of this work on a non-finite value from `source`, located as far as known.
    fn non_finite(
        self,
        source: NonFiniteSource,
        branch: Option<usize>,
        track: Option<usize>,
        stage: Option<usize>,
    ) -> Halt {
        Halt::NonFinite(NonFiniteEvent {
            source,
            replan: self.replan,
            branch,
            track,
            stage,
            anticipatory: self.anticipatory,
        })
    }
}
