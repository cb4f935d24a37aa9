//! The [`Policy`] API and its one implementation over the stateful engine, [`WamPolicy`],
//! generic over the model's [`Adapter`].
//!
//! Per episode: [`Policy::begin`] (or [`Policy::reset`]) binds the instruction — its text
//! embedding is computed once per distinct instruction — and starts a
//! [`wamachine_stateful::Episode`]; per control cycle [`Policy::act`] turns the raw observation
//! into the action chunk (preprocess → engine replan) and [`Policy::anticipate`] runs the
//! anticipatory prefix of the next replan while the actions execute (inline, or on the
//! episode's worker thread with [`Execution::Concurrent`]); [`Policy::finish`] returns the
//! episode's report. [`Policy::fork`] gives another policy of the same model (weights and
//! text cache shared) with its own episodes, e.g. one per client of a server.
//!
//! Episode boundaries a client does not announce: with [`Policy::set_episode_break`] at
//! factor `j`, a real observation whose OR consistency score against the previous real
//! observation of the episode reaches `j·τ` (the profile's components and τ) starts the next
//! episode before it is planned; [`PolicyOutput::new_episode`] says so.

use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use wamachine_stateful::{
    ActionChunk, DitClock, Engine, Episode, EpisodeConfig, EpisodeReport, Execution, Forecast, ModelSpec, Observation,
    Profile, ReplanRecord, WallClock,
};

use crate::adapter::{Adapter, RawInputs};
use crate::error::{PolicyError, Result};
use crate::observation::RawObservation;
use crate::text::InstructionEncoder;

/// Observation-to-action latency of one replan, host clock with device syncs, in ms.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct O2a {
    /// Raw camera frames and state → model-input tensors (CPU pixel work).
    pub preprocess_ms: f64,
    /// VAE encode (+ VLM for Motus) and the condition (context, state token, …).
    pub encode_ms: f64,
    /// DiT computation of the foreground replan (the engine's DiT clock, input/output
    /// projections included).
    pub dit_ms: f64,
    /// Action readout from the final latents and un-normalization.
    pub decode_ms: f64,
    /// The rest inside the replan: solver updates, RR/OR gates, noise, host reads, and the wait
    /// for a concurrent prefix still running when the observation arrived.
    pub other_ms: f64,
    /// From the raw observation to the decoded action chunk on the host.
    pub o2a_ms: f64,
}

/// What [`Policy::act`] returns.
#[derive(Clone, Debug)]
pub struct PolicyOutput {
    /// The executable actions `[horizon, action_dim]` (un-normalized).
    pub actions: ActionChunk,
    pub timing: O2a,
    /// The engine's record of the replan (path, layer evaluations, OR score, the prefix's ψ and
    /// encode times, …), with `o2a_ms`.
    pub record: ReplanRecord,
    /// The episode this replan belongs to.
    pub episode: u64,
    /// The episode started at this observation because it jumped ([`Policy::set_episode_break`]).
    pub new_episode: bool,
    /// The OR consistency score of this observation against the previous real one of the
    /// episode, when the episode break is on and there was one.
    pub observation_change: Option<f64>,
}

/// A closed-loop policy: one instruction per episode, one action chunk per observation.
pub trait Policy: Send {
    /// The model id (`cosmos`, `fastwam`, `motus`).
    fn id(&self) -> &str;

    /// The cameras and state it reads.
    fn inputs(&self) -> &RawInputs;

    /// What the engine sees of the model.
    fn spec(&self) -> &ModelSpec;

    fn profile(&self) -> &Profile;

    /// Replaces the profile (e.g. another mode); refused while an episode runs.
    fn set_profile(&mut self, profile: Profile) -> Result<()>;

    /// Where [`Policy::anticipate`] runs the prefix, from the next episode: inline or on a
    /// worker thread. Both run the same computations in the same order: the same actions.
    fn set_execution(&mut self, execution: Execution);

    /// Also compute the native replan of every observation (untimed, after the prefix) for the
    /// episode report's `action_rmse_vs_native`, from the next episode; it delays the prefix, so
    /// timing runs leave it off.
    fn set_compare_native(&mut self, on: bool);

    /// The DiT clock of every engine built from now on (e.g. CUDA events; the host clock by
    /// default).
    fn set_clock(&mut self, clock: ClockFactory);

    /// Text-encoder calls so far (one per distinct instruction), over all forks.
    fn text_encodes(&self) -> usize;

    /// Start a new episode when a real observation's OR consistency score against the previous
    /// one reaches `factor·τ` (module docs); `None` turns it off (the default).
    fn set_episode_break(&mut self, factor: Option<f64>);

    /// A policy of the same model, profile and settings — weights, encoders and the text cache
    /// shared — with no episode running.
    fn fork(&self) -> Box<dyn Policy>;

    /// Starts episode `episode` (which selects its noise) for `instruction`, ending a running
    /// one; drops all retained state.
    fn begin(&mut self, instruction: &str, episode: u64) -> Result<()>;

    /// Starts the next episode for `instruction`.
    fn reset(&mut self, instruction: &str) -> Result<()>;

    /// The action chunk for the real observation: preprocessing → encoders → DiT (native or
    /// stateful per the profile) → readout → un-normalized actions, with the O2A breakdown.
    fn act(&mut self, observation: &RawObservation) -> Result<PolicyOutput>;

    /// Runs the anticipatory prefix of the next replan under `forecast`, or the model's own
    /// prediction ψ when `None`; call it while the actions execute. A no-op when the profile
    /// skips the prefix (native mode, OR off, κ limit). With [`Execution::Concurrent`] it returns
    /// at once; the next `act` waits for it (the wait is part of its O2A).
    fn anticipate(&mut self, forecast: Option<&RawObservation>) -> Result<()>;

    /// Ends the running episode with its task outcome: its report (`None` if none runs).
    fn finish(&mut self, success: Option<bool>) -> Result<Option<EpisodeReport>>;
}

/// A DiT clock per engine (GPU timers on CUDA; the host clock by default).
pub type ClockFactory = Arc<dyn Fn() -> Result<Box<dyn DitClock>> + Send + Sync>;

/// The instruction encoder, shared by a policy's forks.
type SharedText = Arc<Mutex<Box<dyn InstructionEncoder>>>;

/// The running episode: the driver, its instruction and index, the last real observation.
struct Running<A: Adapter> {
    episode: Episode<A>,
    instruction: String,
    index: u64,
    last: Option<Observation>,
}

/// [`Policy`] over the stateful engine.
pub struct WamPolicy<A: Adapter> {
    adapter: A,
    text: SharedText,
    profile: Profile,
    seed: u64,
    execution: Execution,
    compare_native: bool,
    clock: Option<ClockFactory>,
    episode_break: Option<f64>,
    /// The engine between episodes and the instruction its adapter is bound to.
    idle: Option<(Engine<A>, String)>,
    running: Option<Running<A>>,
    next_episode: u64,
    o2a_ms: Vec<f64>,
}

impl<A: Adapter> WamPolicy<A> {
    /// `profile`: the model's WAMachine profile fitted to its size; `seed`: base seed of the
    /// per-(episode, replan) noise.
    pub fn new(adapter: A, text: Box<dyn InstructionEncoder>, profile: Profile, seed: u64) -> Self {
        Self {
            adapter,
            text: Arc::new(Mutex::new(text)),
            profile,
            seed,
            execution: Execution::Synchronous,
            compare_native: false,
            clock: None,
            episode_break: None,
            idle: None,
            running: None,
            next_episode: 0,
            o2a_ms: Vec::new(),
        }
    }

    /// Native (everything off) or stateful, or an ablation.
    pub fn with_mode(mut self, mode: wamachine_stateful::Mode) -> Result<Self> {
        let profile = self.profile.clone().with_mode(mode);
        self.set_profile(profile)?;
        Ok(self)
    }

    /// Profile overrides (`key=value`, e.g. `or.force=accept`).
    pub fn with_overrides(mut self, overrides: &[&str]) -> Result<Self> {
        let mut profile = self.profile.clone();
        profile
            .apply_overrides(overrides.iter().copied())
            .map_err(|e| PolicyError::Usage(format!("{}: profile override: {e}", self.id())))?;
        self.set_profile(profile)?;
        Ok(self)
    }

    /// [`Policy::set_execution`] (synchronous by default).
    pub fn with_execution(mut self, execution: Execution) -> Self {
        self.set_execution(execution);
        self
    }

    /// [`Policy::set_compare_native`] (off by default).
    pub fn with_compare_native(mut self, on: bool) -> Self {
        self.set_compare_native(on);
        self
    }

    /// [`Policy::set_clock`].
    pub fn with_clock(mut self, clock: ClockFactory) -> Self {
        self.set_clock(clock);
        self
    }

    /// The base seed of the per-(episode, replan) noise.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The adapter, with no instruction bound.
    pub fn adapter(&self) -> &A {
        &self.adapter
    }

    /// The engine between episodes.
    pub fn engine(&self) -> Option<&Engine<A>> {
        self.idle.as_ref().map(|(e, _)| e)
    }

    /// The adapter with `instruction` bound: its prompt's text embedding (encoded once per
    /// distinct prompt).
    pub fn adapter_for(&mut self, instruction: &str) -> Result<A> {
        let prompt = self.adapter.prompt(instruction);
        let text = self.text.lock().unwrap_or_else(PoisonError::into_inner).embed(&prompt)?;
        self.adapter.with_instruction(&prompt, &text)
    }

    /// The OR consistency score of `real` against the episode's previous real observation,
    /// when the episode break is on.
    fn observation_change(&self, real: &Observation) -> Result<Option<f64>> {
        let previous = self.running.as_ref().and_then(|r| r.last.as_ref());
        let (Some(_), Some(previous)) = (self.episode_break, previous) else { return Ok(None) };
        let inputs = self.adapter.score_inputs(previous, real)?;
        Ok(Some(wamachine_stateful::observation_rebind::consistency(&inputs, &self.profile.or.component)?.score))
    }

    /// The idle engine bound to `instruction`: kept from the last episode, or a new one.
    fn engine_for(&mut self, instruction: &str) -> Result<Engine<A>> {
        if let Some((engine, bound)) = self.idle.take() {
            if bound == instruction {
                return Ok(engine);
            }
        }
        let engine = Engine::new(self.adapter_for(instruction)?, self.profile.clone())?;
        Ok(match &self.clock {
            Some(clock) => engine.with_clock(clock()?),
            None => engine,
        })
    }
}

impl<A: Adapter> Policy for WamPolicy<A> {
    fn id(&self) -> &str {
        &self.adapter.spec().id
    }

    fn inputs(&self) -> &RawInputs {
        self.adapter.inputs()
    }

    fn spec(&self) -> &ModelSpec {
        self.adapter.spec()
    }

    fn profile(&self) -> &Profile {
        &self.profile
    }

    fn set_profile(&mut self, profile: Profile) -> Result<()> {
        if self.running.is_some() {
            return Err(PolicyError::Usage(format!("{}: the profile changes between episodes only", self.id())));
        }
        if let Some((engine, _)) = &mut self.idle {
            engine.set_profile(profile.clone())?;
        } else {
            wamachine_stateful::bind_profile(&profile, self.adapter.spec())?;
        }
        self.profile = profile;
        Ok(())
    }

    fn set_execution(&mut self, execution: Execution) {
        self.execution = execution;
    }

    fn set_compare_native(&mut self, on: bool) {
        self.compare_native = on;
    }

    fn set_clock(&mut self, clock: ClockFactory) {
        self.clock = Some(clock);
        self.idle = None;
    }

    fn text_encodes(&self) -> usize {
        self.text.lock().unwrap_or_else(PoisonError::into_inner).encodes()
    }

    fn set_episode_break(&mut self, factor: Option<f64>) {
        self.episode_break = factor;
    }

    fn fork(&self) -> Box<dyn Policy> {
        Box::new(Self {
            adapter: self.adapter.clone(),
            text: self.text.clone(),
            profile: self.profile.clone(),
            seed: self.seed,
            execution: self.execution,
            compare_native: self.compare_native,
            clock: self.clock.clone(),
            episode_break: self.episode_break,
            idle: None,
            running: None,
            next_episode: 0,
            o2a_ms: Vec::new(),
        })
    }

    fn begin(&mut self, instruction: &str, episode: u64) -> Result<()> {
        self.finish(None)?;
        let engine = self.engine_for(instruction)?;
        let config = EpisodeConfig {
            episode,
            seed: self.seed,
            execution: self.execution,
            forecast: Forecast::Model,
            compare_native: self.compare_native,
            max_replans: usize::MAX,
        };
        let driver = Episode::start(engine, config)?;
        self.running =
            Some(Running { episode: driver, instruction: instruction.to_string(), index: episode, last: None });
        self.next_episode = episode.wrapping_add(1);
        self.o2a_ms.clear();
        Ok(())
    }

    fn reset(&mut self, instruction: &str) -> Result<()> {
        self.begin(instruction, self.next_episode)
    }

    fn act(&mut self, observation: &RawObservation) -> Result<PolicyOutput> {
        let t0 = Instant::now();
        if self.running.is_none() {
            return Err(PolicyError::Usage("act before reset".into()));
        }
        let mut obs = self.adapter.preprocess(observation, self.o2a_ms.len() as u64)?;
        let observation_change = self.observation_change(&obs)?;
        let tau = self.profile.or.tau;
        let new_episode = matches!((observation_change, self.episode_break), (Some(s), Some(j)) if s >= j * tau);
        if new_episode {
            let instruction = self.running.as_ref().map(|r| r.instruction.clone()).unwrap_or_default();
            self.reset(&instruction)?;
            obs.index = 0;
        }
        let preprocess_ms = t0.elapsed().as_secs_f64() * 1e3;
        let running = self.running.as_mut().ok_or_else(|| PolicyError::Usage("act before reset".into()))?;
        let out = running.episode.act(&obs)?;
        running.last = Some(obs);
        let episode = running.index;
        let o2a_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.o2a_ms.push(o2a_ms);
        let r = &out.record;
        let (encode_ms, dit_ms, decode_ms) = (r.encode_ms, r.gpu_ms_foreground, r.readout_ms);
        let timing = O2a {
            preprocess_ms,
            encode_ms,
            dit_ms,
            decode_ms,
            other_ms: (o2a_ms - preprocess_ms - encode_ms - dit_ms - decode_ms).max(0.0),
            o2a_ms,
        };
        let mut record = out.record;
        record.o2a_ms = Some(o2a_ms);
        Ok(PolicyOutput { actions: out.actions, timing, record, episode, new_episode, observation_change })
    }

    fn anticipate(&mut self, forecast: Option<&RawObservation>) -> Result<()> {
        let index = self.o2a_ms.len() as u64;
        let predicted = forecast.map(|raw| self.adapter.preprocess(raw, index)).transpose()?;
        let running = self.running.as_mut().ok_or_else(|| PolicyError::Usage("anticipate before reset".into()))?;
        Ok(running.episode.anticipate(predicted)?)
    }

    fn finish(&mut self, success: Option<bool>) -> Result<Option<EpisodeReport>> {
        let Some(Running { mut episode, instruction, .. }) = self.running.take() else { return Ok(None) };
        episode.set_success(success);
        let (engine, mut report) = episode.finish()?;
        // O2A from the raw observation: the preprocessing included
        for (r, o2a) in report.records.iter_mut().zip(&self.o2a_ms) {
            r.o2a_ms = Some(*o2a);
        }
        self.idle = Some((engine, instruction));
        Ok(Some(report))
    }
}

/// The host clock (the default).
pub fn wall_clock() -> ClockFactory {
    Arc::new(|| Ok(Box::new(WallClock::default())))
}
