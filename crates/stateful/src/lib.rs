//! wamachine-stateful: the training-free stateful inference runtime for World Action Models.
//!
//! WAM inference is three nested loops — replans, denoising steps, DiT layers — and each
//! recomputes state that barely changed. This crate keeps that state and adapts it:
//!
//! - [`trajectory_remap`] (TR, across replans): retain x̄ and the direction d at stage r,
//!   initialize the next replan at stage b0 from them (shifted and masked per track);
//! - [`observation_rebind`] (OR, across denoising steps): run the first steps of the next replan
//!   under a *predicted* observation while the actions execute, and keep them if the real
//!   observation is consistent with the prediction;
//! - [`residual_rescale`] (RR, across layers): reuse the middle layers' residual, rescaled, when
//!   the probe residual says the step looks like the last full one;
//! - [`machine`]: the replan protocol (phases, decisions with their evidence, κ streak);
//! - [`Engine`]: composes them over any [`WamModel`]; [`Episode`] drives it in a closed loop,
//!   with the anticipatory prefix on a worker thread;
//! - [`Profile`]: the per-model numbers (`models/<id>.toml` `[profile]`), validated, overridable;
//! - [`metrics`]: the per-replan records and the bench/eval mode report;
//! - [`conformance`]: the checks every model adapter runs on its golden config;
//! - [`baselines`]: the paper's baseline accelerators (RTI-DP, RTC, VLA-Cache, BAC), modes of
//!   the same engine with the mechanisms off.
//!
//! # Usage
//! ```ignore
//! use wamachine_stateful::*;
//! let mut profile = Profile::for_model("models", "cosmos")?;
//! profile.apply_overrides(["or.force=rate:0.838", "rr.force=rate:0.816"])?;   // timing runs
//! let engine = Engine::new(model /* impl WamModel */, profile)?;
//! let config = EpisodeConfig { episode: 0, seed: 195, execution: Execution::Concurrent,
//!                              forecast: Forecast::Model, compare_native: false, max_replans: 50 };
//! let (engine, report) = Episode::run(engine, &mut env /* impl ObservationSource */, config)?;
//! println!("{}", ModeReport::aggregate(&[report]).to_json());
//! ```
//!
//! # Semantic choices where the paper and CONVENTIONS.md are silent
//! Each is a profile option or documented at its definition.
//! - **Layer state per path** ([`residual_rescale`]): (p_a, R_a) belong to one path of one
//!   branch; the first step of a path is a full step that establishes it, every later step
//!   attempts reuse. An accepted prefix and its continuation are one path (the state carries
//!   across rebinding and the gate re-checks it under the real condition;
//!   `rr.reset_on_rebind = true` drops it). Later branches of an accepted replan (Fast-WAM's
//!   action branch) count as the accepted-prefix path.
//! - **Skip-fraction denominator** ([`metrics`]): dense layer evaluations of all denoising steps
//!   of every branch (this reading reproduces the paper's 10.4 % for Motus).
//! - **Retention**: x_r is the latent entering stage r on whichever path completed the replan
//!   (under the predicted condition if the prefix passed r; after rebinding if r is the rebinding
//!   stage). d is normalized over the scope and stored full-size; only its M slots are used.
//! - **Remap mask**: M = target slots whose source (slot + shift) lies in the scope; the rest gets
//!   the model's fresh latent σ_b0·ε with ε from the replan's own generator (so with TR off the
//!   init is exactly the native noise).
//! - **Forced gates**: a forced OR verdict replaces the S test but never the κ limit; a forced RR
//!   verdict replaces the per-stream test once layer state exists (the establishing step stays a
//!   full step). Rates are seeded Bernoulli draws keyed by (seed, episode, replan, branch, stage,
//!   path), independent of execution order. Gate statistics are always computed and traced.
//! - **Non-finite fallback** ([`safety`]): fresh noise, native step count, RR as on the first
//!   replan, all retained state dropped, κ = 0; a second detection in the same replan is an
//!   error and no action is returned. A prefix that hits one makes the next replan that fallback.
//!   NaN injection for tests (`Fault`, `Engine::inject`) exists only with the feature `faults`.
//! - **Unconsumed prefix**: its DiT time, steps and reads are added to the episode's last replan.
//! - **κ reset**: `or.kappa_reset = "every_refresh"` (CONVENTIONS) or `"forced_only"`.
//! - **Prefix bounds**: a branch may run anticipatory steps only if every earlier branch finishes
//!   inside the prefix (Fast-WAM: only the video branch; its action branch needs the final video).
//! - **Sync vs concurrent**: identical computations in identical order; the synchronous driver
//!   runs the prefix inside `anticipate`, outside the O2A window (as the concurrent worker does
//!   while the actions execute).

pub mod baselines;
pub mod conformance;
pub mod engine;
pub mod episode;
pub mod error;
pub mod machine;
pub mod metrics;
pub mod model;
pub mod noise;
pub mod observation_rebind;
pub mod profile;
pub mod residual_rescale;
pub mod safety;
pub mod synthetic;
pub mod trajectory_remap;

pub use baselines::Method;
pub use engine::{bind_profile, ActionChunk, Engine, ReplanOutput};
pub use episode::{Episode, EpisodeConfig, Execution, Forecast, ObservationSource, Recording, SourceStep};
pub use error::{EngineError, ModelError, ModelResult, Result};
pub use machine::{
    Decision, OrDecision, PathKind, Phase, PrefixOutcome, PrefixPlan, RefreshReason, ReplanMachine, ReplanStart,
    RrDecision, TraceEvent, TraceKind, Verdict,
};
pub use metrics::{
    BranchCounters, CostWeighted, DitClock, EpisodeReport, ModeDetails, ModeReport, ReplanPath, ReplanRecord, Road,
    SpanClock, SpanKind, SpanTimes, WallClock,
};
pub use model::{
    score_every_field, BranchSample, BranchSpec, FieldSpec, FieldTokens, ModelSpec, Observation, ScoreInput, StepInput,
    TokenMap, TrackInput, TrackSpec, WamModel,
};
pub use profile::{GateForce, Mechanisms, Mode, Profile, ProfileError};
#[cfg(feature = "faults")]
pub use safety::{Fault, FaultTarget};
pub use safety::{NonFiniteEvent, NonFiniteSource};
pub use synthetic::{SyntheticConfig, SyntheticEnv};
