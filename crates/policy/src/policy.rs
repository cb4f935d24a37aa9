//! The [`Policy`] API and its one implementation over the stateful engine, [`WamPolicy`],
//! generic over a per-model [`Kit`] (preprocessing, text prompt, encoders, adapter).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use candle_core::Tensor;
use wamachine_stateful::{
    DitClock, Engine, EngineError, Execution, Mode, Observation, Profile, ReplanRecord, TraceEvent, WallClock,
};
use wamachine_text::{InstructionCache, TextEncoder, TextTokenizer, Tokens};

use crate::error::{PolicyError, Result};
use crate::observation::RawObservation;
use crate::pixels::{Pipeline, PixelModel, StageTimes};

/// A closed-loop policy: one instruction per episode, one action chunk per observation.
pub trait Policy {
    /// Starts an episode for `instruction`: tokenizes and text-encodes it (once per distinct
    /// instruction; later episodes reuse the cached embedding) and drops all retained state.
    fn reset(&mut self, instruction: &str) -> Result<()>;

    /// The action chunk for the real observation: preprocessing → encoders → DiT (native or
    /// stateful per the profile) → readout → un-normalized actions, with the O2A breakdown.
    fn act(&mut self, observation: &RawObservation) -> Result<ActionChunk>;

    /// Runs the anticipatory prefix of the next replan under the model's own prediction (the
    /// decoded predicted frames); call it while the actions execute. A no-op when the profile
    /// skips the prefix (native mode, OR off, κ limit). With [`Execution::Concurrent`] it
    /// returns at once and the prefix runs on a worker thread; the next `act` waits for it
    /// (the wait is part of its O2A) and reports it in [`WamPolicy::last_anticipation`].
    fn anticipate(&mut self) -> Result<Anticipation>;
}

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
    /// The rest inside the replan: solver updates, RR/OR gates, noise, host reads.
    pub other_ms: f64,
    /// From the raw observation to the decoded action chunk on the host.
    pub o2a_ms: f64,
}

/// What a replan returns.
#[derive(Clone, Debug)]
pub struct ActionChunk {
    /// Replan index within the episode.
    pub replan: usize,
    /// `[horizon, action_dim]`.
    pub shape: Vec<usize>,
    /// Row-major executable actions (un-normalized).
    pub values: Vec<f32>,
    pub timing: O2a,
    /// The engine's record of the replan (path, layer evaluations, OR score, …), with `o2a_ms`.
    pub record: ReplanRecord,
}

impl ActionChunk {
    /// Row `i` of the chunk.
    pub fn row(&self, i: usize) -> &[f32] {
        let d = self.shape[1];
        &self.values[i * d..(i + 1) * d]
    }
}

/// What [`Policy::anticipate`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Anticipation {
    /// VAE decode of the predicted frames (ψ), ms; 0 when no prefix ran.
    pub forecast_ms: f64,
    /// Encoding of the predicted observation, ms.
    pub encode_ms: f64,
    pub wall_ms: f64,
}

/// A text encoder that counts its calls (the policy reports how often it ran).
pub struct CountingEncoder<E> {
    inner: E,
    calls: Arc<AtomicUsize>,
}

impl<E> CountingEncoder<E> {
    pub fn new(inner: E) -> Self {
        Self { inner, calls: Arc::default() }
    }

    pub fn calls(&self) -> usize {
        self.calls.load(Ordering::Relaxed)
    }
}

impl<E: TextEncoder> TextEncoder for CountingEncoder<E> {
    fn id(&self) -> &str {
        self.inner.id()
    }

    fn encode(&self, tokens: &Tokens) -> candle_core::Result<Tensor> {
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.inner.encode(tokens)
    }
}

/// Tokenizer + encoder + per-instruction cache.
pub struct TextStage<E> {
    cache: InstructionCache<CountingEncoder<E>>,
}

impl<E: TextEncoder> TextStage<E> {
    pub fn new(tokenizer: TextTokenizer, encoder: E) -> Self {
        Self { cache: InstructionCache::new(tokenizer, CountingEncoder::new(encoder)) }
    }

    /// `[1, text_len, dim]`, encoded on the first request of `prompt` only.
    pub fn embed(&mut self, prompt: &str) -> Result<Tensor> {
        Ok(self.cache.embed(prompt)?)
    }

    /// Encoder calls so far.
    pub fn encodes(&self) -> usize {
        self.cache.encoder().calls()
    }

    pub fn cache(&mut self) -> &mut InstructionCache<CountingEncoder<E>> {
        &mut self.cache
    }
}

/// The model-specific parts of a [`WamPolicy`].
pub trait Kit {
    type Pipeline: Pipeline;

    /// Model id (`cosmos`, `fastwam`, `motus`).
    fn id(&self) -> &'static str;
    /// The text the encoders see for an instruction (the model's prompt template).
    fn prompt(&self, instruction: &str) -> String;
    /// The (cached) text embedding of a prompt.
    fn embed(&mut self, prompt: &str) -> Result<Tensor>;
    /// Text-encoder calls so far.
    fn text_encodes(&self) -> usize;
    /// The pipeline (adapter + encoders) of one instruction; `predictions`: whether ψ (the
    /// decode of the predicted frames) is needed — the profile has Observation Rebinding on.
    fn pipeline(&self, text: &Tensor, prompt: &str, predictions: bool) -> Result<Self::Pipeline>;
    /// Raw observation → model-input observation (checks sizes, channels, state).
    fn preprocess(&self, raw: &RawObservation, index: u64) -> Result<Observation>;
}

/// A DiT clock per engine (GPU timers on CUDA; the host clock by default).
pub type ClockFactory = Box<dyn Fn() -> Box<dyn DitClock> + Send>;

type PolicyEngine<K> = Engine<PixelModel<<K as Kit>::Pipeline>>;
type Worker<K> = std::thread::JoinHandle<(PolicyEngine<K>, std::result::Result<(), EngineError>, f64)>;

/// [`Policy`] over the stateful engine.
pub struct WamPolicy<K: Kit> {
    kit: K,
    profile: Profile,
    seed: u64,
    clock: Option<ClockFactory>,
    execution: Execution,
    engine: Option<PolicyEngine<K>>,
    worker: Option<Worker<K>>,
    last_anticipation: Option<Anticipation>,
    times: Arc<Mutex<StageTimes>>,
    instruction: Option<String>,
    episodes: u64,
    replans: u64,
}

impl<K: Kit> WamPolicy<K> {
    /// `profile`: the model's WAMachine profile fitted to its size; `seed`: base seed of the
    /// per-(episode, replan) noise.
    pub fn new(kit: K, profile: Profile, seed: u64) -> Self {
        Self {
            kit,
            profile,
            seed,
            clock: None,
            execution: Execution::Synchronous,
            engine: None,
            worker: None,
            last_anticipation: None,
            times: Arc::default(),
            instruction: None,
            episodes: 0,
            replans: 0,
        }
    }

    /// Native (everything off) or stateful, or an ablation; applies from the next `reset`.
    pub fn with_mode(mut self, mode: Mode) -> Self {
        self.profile = self.profile.with_mode(mode);
        self.engine = None;
        self.instruction = None;
        self
    }

    /// Where [`Policy::anticipate`] runs the prefix: inline (default) or on a worker thread.
    /// Both run the same computations in the same order, so the actions are identical.
    pub fn with_execution(mut self, execution: Execution) -> Self {
        self.execution = execution;
        self
    }

    /// The last anticipatory prefix (for a concurrent one: known once the next `act` joined it).
    pub fn last_anticipation(&self) -> Option<&Anticipation> {
        self.last_anticipation.as_ref()
    }

    /// Profile overrides (`key=value`, e.g. `or.force=accept`); apply from the next `reset`.
    pub fn with_overrides(mut self, overrides: &[&str]) -> Result<Self> {
        self.profile
            .apply_overrides(overrides.iter().copied())
            .map_err(|e| PolicyError::Usage(format!("{}: profile override: {e}", self.kit.id())))?;
        self.engine = None;
        self.instruction = None;
        Ok(self)
    }

    /// The DiT clock of every engine (e.g. CUDA events).
    pub fn with_clock(mut self, clock: ClockFactory) -> Self {
        self.clock = Some(clock);
        self
    }

    pub fn kit(&self) -> &K {
        &self.kit
    }

    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// Text-encoder calls so far (one per distinct instruction).
    pub fn text_encodes(&self) -> usize {
        self.kit.text_encodes()
    }

    /// The engine of the current episode (`None` while a concurrent prefix runs).
    pub fn engine(&self) -> Option<&PolicyEngine<K>> {
        self.engine.as_ref()
    }

    /// Ends the episode (after any running prefix): the engine's records and trace.
    pub fn finish(&mut self) -> Result<Option<(Vec<ReplanRecord>, Vec<TraceEvent>)>> {
        self.join()?;
        Ok(self.engine.as_mut().map(|e| e.end_episode()))
    }

    /// Waits for a concurrent prefix and takes the engine back.
    fn join(&mut self) -> Result<()> {
        let Some(worker) = self.worker.take() else { return Ok(()) };
        let (engine, result, wall_ms) =
            worker.join().map_err(|_| PolicyError::Usage(format!("{}: the prefix worker panicked", self.kit.id())))?;
        self.engine = Some(engine);
        let st = self.take_times();
        self.last_anticipation = Some(Anticipation { forecast_ms: st.forecast_ms, encode_ms: st.encode_ms, wall_ms });
        Ok(result?)
    }

    fn engine_mut(&mut self) -> Result<&mut PolicyEngine<K>> {
        self.engine.as_mut().ok_or_else(|| PolicyError::Usage(format!("{}: act before reset", self.kit.id())))
    }

    fn take_times(&self) -> StageTimes {
        self.times.lock().map(|mut t| std::mem::take(&mut *t)).unwrap_or_default()
    }
}

impl<K: Kit> Policy for WamPolicy<K> {
    fn reset(&mut self, instruction: &str) -> Result<()> {
        self.join()?;
        let episode = self.episodes;
        if self.instruction.as_deref() != Some(instruction) || self.engine.is_none() {
            let prompt = self.kit.prompt(instruction);
            let text = self.kit.embed(&prompt)?;
            let model = PixelModel::new(self.kit.pipeline(&text, &prompt, self.profile.mechanisms.or)?);
            self.times = model.times();
            let mut engine = Engine::new(model, self.profile.clone())?;
            if let Some(clock) = &self.clock {
                engine = engine.with_clock(clock());
            }
            self.engine = Some(engine);
            self.instruction = Some(instruction.to_string());
        }
        let seed = self.seed;
        let engine = self.engine_mut()?;
        engine.end_episode();
        engine.begin_episode(episode, seed);
        self.episodes += 1;
        self.replans = 0;
        self.take_times();
        Ok(())
    }

    fn act(&mut self, observation: &RawObservation) -> Result<ActionChunk> {
        let t0 = Instant::now();
        // a prefix still running when the observation arrives delays the replan (part of O2A)
        self.join()?;
        self.engine_mut()?;
        let obs = self.kit.preprocess(observation, self.replans)?;
        let preprocess_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.take_times();
        let out = self.engine_mut()?.replan(&obs)?;
        let o2a_ms = t0.elapsed().as_secs_f64() * 1e3;
        let st = self.take_times();
        self.replans += 1;
        let dit_ms = out.record.gpu_ms_foreground;
        let timing = O2a {
            preprocess_ms,
            encode_ms: st.encode_ms,
            dit_ms,
            decode_ms: st.decode_ms,
            other_ms: (o2a_ms - preprocess_ms - st.encode_ms - dit_ms - st.decode_ms).max(0.0),
            o2a_ms,
        };
        let mut record = out.record;
        record.o2a_ms = Some(o2a_ms);
        let a = out.actions;
        Ok(ActionChunk { replan: a.replan, shape: a.shape, values: a.values, timing, record })
    }

    fn anticipate(&mut self) -> Result<Anticipation> {
        self.join()?;
        self.engine_mut()?;
        self.take_times();
        let t0 = Instant::now();
        if self.execution == Execution::Concurrent {
            let mut engine = self.engine.take().expect("checked above");
            let worker = std::thread::Builder::new()
                .name(format!("wamachine-policy-{}", self.kit.id()))
                .spawn(move || {
                    let r = engine.anticipate(None);
                    (engine, r, t0.elapsed().as_secs_f64() * 1e3)
                })
                .map_err(|e| PolicyError::Usage(format!("cannot start the prefix worker: {e}")))?;
            self.worker = Some(worker);
            return Ok(Anticipation::default());
        }
        self.engine_mut()?.anticipate(None)?;
        let st = self.take_times();
        let a = Anticipation {
            forecast_ms: st.forecast_ms,
            encode_ms: st.encode_ms,
            wall_ms: t0.elapsed().as_secs_f64() * 1e3,
        };
        self.last_anticipation = Some(a.clone());
        Ok(a)
    }
}

/// The host clock (the default).
pub fn wall_clock() -> ClockFactory {
    Box::new(|| Box::new(WallClock::default()))
}
