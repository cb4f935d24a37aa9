//! The replan state machine: phases, the decisions taken between them (each with its
//! evidence), and the κ streak — pure logic, no tensors, so every transition is unit-tested.
//!
//! One replan cycle, as the paper's algorithm (§2) reads:
//!
//! ```text
//!   AwaitingObservation ──obs, first replan──────────────► First
//!   AwaitingObservation ──obs, prefix ready, S<τ, κ<κmax──► Continuing       (κ += 1)
//!   AwaitingObservation ──obs, otherwise─────────────────► Refreshing(why)  (κ = 0)
//!   First | Continuing | Refreshing ──actions──► PrefixRunning        (prefix for the next replan)
//!                                   └─actions──► AwaitingObservation  (prefix skipped: κ = κmax, OR off)
//!   PrefixRunning ──prefix retained / failed──► AwaitingObservation
//!   First | Continuing | Refreshing ──non-finite──► Refreshing(NonFinite)  (fresh noise, κ = 0)
//! ```

use std::fmt;

use serde::{Deserialize, Serialize};
use wamachine_core::Stream;

use crate::observation_rebind::{Consistency, OrGate, OrVerdict, RejectReason};
use crate::profile::KappaReset;
use crate::residual_rescale::StreamGate;
use crate::safety::{NonFiniteEvent, NonFiniteSource};

/// The execution path a branch trajectory belongs to (§4): it sets the step count and whether
/// Residual Rescaling runs (`rr_paths` of the profile).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PathKind {
    /// Native steps from fresh noise: the first replan of an episode, and the non-finite fallback.
    First,
    /// The anticipatory prefix and, once accepted, its continuation under the real condition
    /// (the accepted-prefix path); later branches of an accepted replan belong to it too.
    Prefix,
    /// From the TR init under the real condition (rejected prefix, forced refresh, OR off).
    Refresh,
}

impl fmt::Display for PathKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PathKind::First => "first",
            PathKind::Prefix => "prefix",
            PathKind::Refresh => "refresh",
        })
    }
}

/// Why a replan runs from the TR init (or from fresh noise) under the real condition.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefreshReason {
    /// The prefix was rejected (S ≥ τ, or a forced reject).
    Rejected,
    /// κ reached κ_max: this replan's prefix was skipped.
    KappaLimit,
    /// Observation Rebinding is off.
    OrDisabled,
    /// No predicted observation was available for a prefix.
    NoForecast,
    /// A non-finite value was detected: fresh noise, native step count, no retained state.
    NonFinite(NonFiniteSource),
}

/// Where the replan protocol stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The first replan of the episode: native steps from fresh noise.
    First,
    /// The anticipatory prefix of the next replan runs under the predicted condition.
    PrefixRunning,
    /// Waiting for the real observation (with or without a retained prefix).
    AwaitingObservation,
    /// An accepted prefix continues from its retained state under the real condition.
    Continuing,
    /// The replan runs from the TR init (or fresh noise) under the real condition.
    Refreshing(RefreshReason),
}

/// What happens to the anticipatory prefix of the next replan.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefixPlan {
    Run,
    /// κ = κ_max: forced refresh, the prefix is skipped.
    SkipKappaLimit {
        kappa: u32,
    },
    SkipOrDisabled,
}

/// How an anticipatory prefix ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrefixOutcome {
    /// Latent and solver history retained at the rebinding stage.
    Retained,
    /// No predicted observation: nothing ran.
    NoForecast,
    /// A non-finite value stopped it; the next replan falls back to fresh noise.
    Failed(NonFiniteSource),
}

/// Whether a gate verdict came from its own test or from a profile override.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Natural,
    Forced,
}

/// The Observation Rebinding decision with its evidence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OrDecision {
    /// Rebind to the real condition and continue; κ is the streak after the increment.
    Accept { score: Consistency, kappa: u32, verdict: Verdict },
    /// Refresh; κ is the streak before the reset.
    Reject { score: Consistency, kappa: u32, reason: RejectReason, verdict: Verdict },
}

/// The Residual Rescaling decision of one step with its evidence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RrDecision {
    /// First full step of the path: it establishes the layer state (p_a, R_a); no gate.
    Establish,
    /// The middle is reused: `h_e = h_s + α·R_a` per stream.
    Reuse { streams: Vec<StreamGate>, verdict: Verdict },
    /// The middle is computed and (p_a, R_a) refreshed.
    Recompute { streams: Vec<StreamGate>, verdict: Verdict },
}

impl RrDecision {
    /// The per-stream evidence (empty for `Establish`).
    pub fn streams(&self) -> &[StreamGate] {
        match self {
            RrDecision::Establish => &[],
            RrDecision::Reuse { streams, .. } | RrDecision::Recompute { streams, .. } => streams,
        }
    }

    /// α of one stream, if gated.
    pub fn alpha(&self, stream: Stream) -> Option<f64> {
        self.streams().iter().find(|g| g.stream == stream).map(|g| g.alpha)
    }
}

/// A decision of the replan protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Decision {
    Prefix(PrefixPlan),
    PrefixEnded(PrefixOutcome),
    Rebind(OrDecision),
    Residual { branch: usize, stage: usize, path: PathKind, anticipatory: bool, decision: RrDecision },
    NonFinite(NonFiniteEvent),
}

/// One line of a trace.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TraceKind {
    Phase(Phase),
    Decision(Decision),
}

/// A trace entry: the replan it belongs to (a prefix belongs to the replan it anticipates).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceEvent {
    pub replan: usize,
    pub kind: TraceKind,
}

/// How a replan started, as the machine decided it on the real observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplanStart {
    First,
    /// Rebind the retained prefix and continue.
    Continue,
    Refresh(RefreshReason),
}

impl ReplanStart {
    pub fn phase(&self) -> Phase {
        match self {
            ReplanStart::First => Phase::First,
            ReplanStart::Continue => Phase::Continuing,
            ReplanStart::Refresh(r) => Phase::Refreshing(*r),
        }
    }
}

/// A transition the protocol does not allow.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("replan {replan}: `{event}` is not allowed in phase {phase:?}")]
pub struct TransitionError {
    pub replan: usize,
    pub phase: Phase,
    pub event: &'static str,
}

/// What the machine knows about the prefix of the upcoming replan.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PrefixStatus {
    None(Option<RefreshReason>),
    Running,
    Ready,
    Failed(NonFiniteSource),
}

/// The replan protocol of one episode: phase, κ streak, the OR gate, and the trace.
#[derive(Clone, Debug)]
pub struct ReplanMachine {
    phase: Phase,
    kappa: u32,
    kappa_reset: KappaReset,
    or_enabled: bool,
    gate: OrGate,
    /// Index of the current replan (the one being computed, or the next one while awaiting).
    replan: usize,
    started: bool,
    prefix: PrefixStatus,
    trace: Vec<TraceEvent>,
}

impl ReplanMachine {
    pub fn new(gate: OrGate, or_enabled: bool, kappa_reset: KappaReset) -> Self {
        Self {
            phase: Phase::AwaitingObservation,
            kappa: 0,
            kappa_reset,
            or_enabled,
            gate,
            replan: 0,
            started: false,
            prefix: PrefixStatus::None(None),
            trace: Vec::new(),
        }
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The current κ streak.
    pub fn kappa(&self) -> u32 {
        self.kappa
    }

    /// Index of the replan being computed (or awaited).
    pub fn replan(&self) -> usize {
        self.replan
    }

    /// True if a prefix for the awaited replan has been retained.
    pub fn prefix_ready(&self) -> bool {
        self.prefix == PrefixStatus::Ready
    }

    /// Takes the trace recorded so far.
    pub fn drain_trace(&mut self) -> Vec<TraceEvent> {
        std::mem::take(&mut self.trace)
    }

    /// Records a decision taken outside the machine (RR gates, non-finite events).
    pub fn record(&mut self, replan: usize, decision: Decision) {
        self.trace.push(TraceEvent { replan, kind: TraceKind::Decision(decision) });
    }

    fn enter(&mut self, phase: Phase) {
        self.phase = phase;
        self.trace.push(TraceEvent { replan: self.replan, kind: TraceKind::Phase(phase) });
    }

    fn refuse(&self, event: &'static str) -> TransitionError {
        TransitionError { replan: self.replan, phase: self.phase, event }
    }

    fn in_replan(&self) -> bool {
        matches!(self.phase, Phase::First | Phase::Continuing | Phase::Refreshing(_))
    }

    /// The real observation arrived. `score` is the consistency of the retained prefix's
    /// predicted observation with it (required iff a prefix is ready); `forced` a forced verdict
    /// of the OR gate (`Some(true)` accept, `Some(false)` reject).
    pub fn observe(
        &mut self,
        score: Option<Consistency>,
        forced: Option<bool>,
    ) -> Result<ReplanStart, TransitionError> {
        if self.phase != Phase::AwaitingObservation {
            return Err(self.refuse("observe"));
        }
        let start = if !self.started {
            ReplanStart::First
        } else {
            match self.prefix {
                PrefixStatus::Running => return Err(self.refuse("observe while the prefix runs")),
                PrefixStatus::Failed(src) => ReplanStart::Refresh(RefreshReason::NonFinite(src)),
                PrefixStatus::None(reason) => ReplanStart::Refresh(reason.unwrap_or(RefreshReason::OrDisabled)),
                PrefixStatus::Ready => {
                    let score = score.ok_or(self.refuse("observe a ready prefix without a score"))?;
                    let verdict = if forced.is_some() { Verdict::Forced } else { Verdict::Natural };
                    match self.gate.decide(score.score, self.kappa, forced) {
                        OrVerdict::Accept => {
                            self.kappa += 1;
                            self.record(
                                self.replan,
                                Decision::Rebind(OrDecision::Accept { score, kappa: self.kappa, verdict }),
                            );
                            ReplanStart::Continue
                        }
                        OrVerdict::Reject(reason) => {
                            let kappa = self.kappa;
                            self.record(
                                self.replan,
                                Decision::Rebind(OrDecision::Reject { score, kappa, reason, verdict }),
                            );
                            ReplanStart::Refresh(RefreshReason::Rejected)
                        }
                    }
                }
            }
        };
        if let ReplanStart::Refresh(reason) = start {
            self.reset_kappa(reason);
        }
        self.started = true;
        self.prefix = PrefixStatus::None(None);
        self.enter(start.phase());
        Ok(start)
    }

    fn reset_kappa(&mut self, reason: RefreshReason) {
        let reset = match reason {
            RefreshReason::Rejected => self.kappa_reset == KappaReset::EveryRefresh,
            RefreshReason::KappaLimit | RefreshReason::NonFinite(_) => true,
            RefreshReason::OrDisabled | RefreshReason::NoForecast => self.kappa_reset == KappaReset::EveryRefresh,
        };
        if reset {
            self.kappa = 0;
        }
    }

    /// A non-finite value was detected during the current replan: it restarts from fresh noise.
    /// Refused if the replan already is that fallback (the caller must give up).
    pub fn non_finite(&mut self, source: NonFiniteSource) -> Result<(), TransitionError> {
        if !self.in_replan() || matches!(self.phase, Phase::Refreshing(RefreshReason::NonFinite(_))) {
            return Err(self.refuse("non-finite fallback"));
        }
        self.kappa = 0;
        self.enter(Phase::Refreshing(RefreshReason::NonFinite(source)));
        Ok(())
    }

    /// The actions of the current replan are out; decides the prefix of the next replan.
    pub fn actions_emitted(&mut self) -> Result<PrefixPlan, TransitionError> {
        if !self.in_replan() {
            return Err(self.refuse("actions emitted"));
        }
        self.replan += 1;
        let plan = if !self.or_enabled {
            PrefixPlan::SkipOrDisabled
        } else if self.kappa >= self.gate.kappa_max {
            PrefixPlan::SkipKappaLimit { kappa: self.kappa }
        } else {
            PrefixPlan::Run
        };
        self.record(self.replan, Decision::Prefix(plan));
        match plan {
            PrefixPlan::Run => {
                self.prefix = PrefixStatus::Running;
                self.enter(Phase::PrefixRunning);
            }
            PrefixPlan::SkipKappaLimit { .. } => {
                self.prefix = PrefixStatus::None(Some(RefreshReason::KappaLimit));
                self.enter(Phase::AwaitingObservation);
            }
            PrefixPlan::SkipOrDisabled => {
                self.prefix = PrefixStatus::None(Some(RefreshReason::OrDisabled));
                self.enter(Phase::AwaitingObservation);
            }
        }
        Ok(plan)
    }

    /// The prefix ended.
    pub fn prefix_ended(&mut self, outcome: PrefixOutcome) -> Result<(), TransitionError> {
        if self.phase != Phase::PrefixRunning {
            return Err(self.refuse("prefix ended"));
        }
        self.prefix = match outcome {
            PrefixOutcome::Retained => PrefixStatus::Ready,
            PrefixOutcome::NoForecast => PrefixStatus::None(Some(RefreshReason::NoForecast)),
            PrefixOutcome::Failed(src) => PrefixStatus::Failed(src),
        };
        self.record(self.replan, Decision::PrefixEnded(outcome));
        self.enter(Phase::AwaitingObservation);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation_rebind::ComponentError;

    fn machine(kappa_max: u32) -> ReplanMachine {
        ReplanMachine::new(OrGate { tau: 0.12, kappa_max }, true, KappaReset::EveryRefresh)
    }

    fn score(s: f64) -> Option<Consistency> {
        Some(Consistency { score: s, components: vec![ComponentError { name: "state".into(), weight: 1.0, error: s }] })
    }

    /// Runs one replan cycle after the first: emits actions, ends the prefix, observes.
    fn cycle(m: &mut ReplanMachine, s: f64) -> ReplanStart {
        if m.actions_emitted().unwrap() == PrefixPlan::Run {
            m.prefix_ended(PrefixOutcome::Retained).unwrap();
            m.observe(score(s), None).unwrap()
        } else {
            m.observe(None, None).unwrap()
        }
    }

    #[test]
    fn first_replan_then_accept_reject() {
        let mut m = machine(3);
        assert_eq!(m.phase(), Phase::AwaitingObservation);
        assert_eq!(m.observe(None, None).unwrap(), ReplanStart::First);
        assert_eq!(m.phase(), Phase::First);
        assert_eq!(m.actions_emitted().unwrap(), PrefixPlan::Run);
        assert_eq!(m.phase(), Phase::PrefixRunning);
        assert_eq!(m.replan(), 1);
        m.prefix_ended(PrefixOutcome::Retained).unwrap();
        assert!(m.prefix_ready());
        assert_eq!(m.observe(score(0.05), None).unwrap(), ReplanStart::Continue);
        assert_eq!((m.phase(), m.kappa()), (Phase::Continuing, 1));
        // A rejected prefix resets κ.
        assert_eq!(cycle(&mut m, 0.5), ReplanStart::Refresh(RefreshReason::Rejected));
        assert_eq!((m.phase(), m.kappa()), (Phase::Refreshing(RefreshReason::Rejected), 0));
        let trace = m.drain_trace();
        let rejects: Vec<_> = trace
            .iter()
            .filter_map(|e| match &e.kind {
                TraceKind::Decision(Decision::Rebind(OrDecision::Reject { score, kappa, reason, .. })) => {
                    Some((e.replan, score.score, *kappa, *reason))
                }
                _ => None,
            })
            .collect();
        assert_eq!(rejects, vec![(2, 0.5, 1, RejectReason::ScoreAboveTau)]);
    }

    #[test]
    fn kappa_max_forces_a_refresh_and_skips_the_prefix() {
        let mut m = machine(3);
        m.observe(None, None).unwrap();
        for k in 1..=3 {
            assert_eq!(cycle(&mut m, 0.01), ReplanStart::Continue);
            assert_eq!(m.kappa(), k);
        }
        // κ = κ_max: the next prefix is skipped, the replan is a forced refresh, κ resets.
        assert_eq!(m.actions_emitted().unwrap(), PrefixPlan::SkipKappaLimit { kappa: 3 });
        assert_eq!(m.phase(), Phase::AwaitingObservation);
        assert!(m.prefix_ended(PrefixOutcome::Retained).is_err(), "no prefix is running");
        assert_eq!(m.observe(None, None).unwrap(), ReplanStart::Refresh(RefreshReason::KappaLimit));
        assert_eq!(m.kappa(), 0);
        assert_eq!(cycle(&mut m, 0.01), ReplanStart::Continue);
        assert_eq!(m.kappa(), 1);
    }

    #[test]
    fn kappa_max_one_alternates() {
        let mut m = machine(1);
        m.observe(None, None).unwrap();
        let starts: Vec<_> = (0..4).map(|_| cycle(&mut m, 0.0)).collect();
        assert_eq!(
            starts,
            vec![
                ReplanStart::Continue,
                ReplanStart::Refresh(RefreshReason::KappaLimit),
                ReplanStart::Continue,
                ReplanStart::Refresh(RefreshReason::KappaLimit)
            ]
        );
    }

    #[test]
    fn forced_verdicts_and_kappa_reset_option() {
        let mut m = ReplanMachine::new(OrGate { tau: 0.12, kappa_max: 3 }, true, KappaReset::ForcedOnly);
        m.observe(None, None).unwrap();
        m.actions_emitted().unwrap();
        m.prefix_ended(PrefixOutcome::Retained).unwrap();
        // S far above τ, but forced accept.
        assert_eq!(m.observe(score(9.0), Some(true)).unwrap(), ReplanStart::Continue);
        m.actions_emitted().unwrap();
        m.prefix_ended(PrefixOutcome::Retained).unwrap();
        // S below τ, forced reject; with `forced_only` κ survives a rejected prefix.
        assert_eq!(m.observe(score(0.0), Some(false)).unwrap(), ReplanStart::Refresh(RefreshReason::Rejected));
        assert_eq!(m.kappa(), 1);
        let forced = m
            .drain_trace()
            .into_iter()
            .filter(|e| matches!(&e.kind, TraceKind::Decision(Decision::Rebind(d)) if matches!(d,
                OrDecision::Accept { verdict: Verdict::Forced, .. } | OrDecision::Reject { verdict: Verdict::Forced, reason: RejectReason::Forced, .. })))
            .count();
        assert_eq!(forced, 2);
    }

    #[test]
    fn or_disabled_never_runs_a_prefix() {
        let mut m = ReplanMachine::new(OrGate { tau: 0.12, kappa_max: 3 }, false, KappaReset::EveryRefresh);
        m.observe(None, None).unwrap();
        assert_eq!(m.actions_emitted().unwrap(), PrefixPlan::SkipOrDisabled);
        assert_eq!(m.observe(None, None).unwrap(), ReplanStart::Refresh(RefreshReason::OrDisabled));
    }

    #[test]
    fn failed_or_missing_prefix() {
        let mut m = machine(3);
        m.observe(None, None).unwrap();
        m.actions_emitted().unwrap();
        m.prefix_ended(PrefixOutcome::Failed(NonFiniteSource::Endpoint)).unwrap();
        assert_eq!(
            m.observe(None, None).unwrap(),
            ReplanStart::Refresh(RefreshReason::NonFinite(NonFiniteSource::Endpoint))
        );
        m.actions_emitted().unwrap();
        m.prefix_ended(PrefixOutcome::NoForecast).unwrap();
        assert_eq!(m.observe(None, None).unwrap(), ReplanStart::Refresh(RefreshReason::NoForecast));
    }

    #[test]
    fn non_finite_fallback_once_per_replan() {
        let mut m = machine(3);
        assert!(m.non_finite(NonFiniteSource::ModelOutput).is_err(), "not inside a replan");
        m.observe(None, None).unwrap();
        m.actions_emitted().unwrap();
        m.prefix_ended(PrefixOutcome::Retained).unwrap();
        m.observe(score(0.0), None).unwrap();
        assert_eq!(m.kappa(), 1);
        m.non_finite(NonFiniteSource::MiddleResidual).unwrap();
        assert_eq!(m.phase(), Phase::Refreshing(RefreshReason::NonFinite(NonFiniteSource::MiddleResidual)));
        assert_eq!(m.kappa(), 0);
        assert!(m.non_finite(NonFiniteSource::ModelOutput).is_err(), "the fallback itself failed");
        assert_eq!(m.actions_emitted().unwrap(), PrefixPlan::Run);
    }

    #[test]
    fn illegal_transitions_are_refused() {
        let mut m = machine(3);
        assert!(m.actions_emitted().is_err());
        assert!(m.prefix_ended(PrefixOutcome::Retained).is_err());
        m.observe(None, None).unwrap();
        assert!(m.observe(None, None).is_err(), "observe twice");
        m.actions_emitted().unwrap();
        assert!(m.observe(score(0.0), None).is_err(), "observe while the prefix runs");
        assert!(m.actions_emitted().is_err());
        m.prefix_ended(PrefixOutcome::Retained).unwrap();
        assert!(m.observe(None, None).is_err(), "a ready prefix needs a score");
    }
}
