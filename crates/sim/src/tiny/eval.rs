//! Closed-loop evaluation of a trained model on the road: every episode runs the model's
//! [`wamachine_policy::WamPolicy`] against the task's [`SimEnv`], driven by
//! [`wamachine_policy::run_episode`], in each requested [`Mode`] (native, stateful, and the
//! ablations) on the same episodes and the same noise
//! (each (episode, replan) has its own generator). The result is the bench report shape
//! (CONVENTIONS "Names") with `success_rate` in every mode.

use std::time::Instant;

use serde::Serialize;
use serde_json::{json, Value};
use std::collections::BTreeMap;

use wamachine_policy::{run_episode, Policy, PolicyError};
use wamachine_stateful::{
    Decision, EpisodeReport, Execution, Mode, ModeDetails, ModeReport, OrDecision, Profile, RrDecision, TraceKind,
};

use crate::config::TaskConfig;
use crate::controller::EpisodeOutcome;
use crate::env::SimEnv;
use crate::tiny::model::TinyModel;
use crate::world::Split;

/// A trained model folder of the task as a road policy (the tiny Cosmos model, the Fast-WAM and
/// the Motus ones).
pub trait TrainedModel {
    /// The task it was trained on (and is evaluated on).
    fn task(&self) -> &TaskConfig;

    /// A short size label, e.g. `D96-L8`.
    fn size_label(&self) -> String;

    /// The model as a policy under `profile`; `seed` is the base seed of the noise.
    fn policy(&self, profile: Profile, seed: u64) -> Result<Box<dyn Policy>, PolicyError>;
}

impl TrainedModel for TinyModel {
    fn task(&self) -> &TaskConfig {
        &self.file().task
    }

    fn size_label(&self) -> String {
        self.file().tiny.size_label()
    }

    fn policy(&self, profile: Profile, seed: u64) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(TinyModel::policy(self, profile, seed)?))
    }
}

/// What to run.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub split: Split,
    /// Episodes `first..first + episodes` of the split.
    pub first: u64,
    pub episodes: u64,
    /// Base seed of the per-(episode, replan) noise.
    pub seed: u64,
    pub modes: Vec<Mode>,
    /// Compute the native replan of every real observation in the non-native modes and report
    /// the action RMSE (untimed; delays the prefix worker, so leave it off for timing).
    pub compare_native: bool,
    pub execution: Execution,
    /// Stop every episode after this many replans (`usize::MAX`: run each to its end).
    pub max_replans: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            split: Split::Heldout,
            first: 0,
            episodes: 200,
            seed: 195,
            modes: vec![Mode::Native, Mode::Stateful],
            compare_native: true,
            execution: Execution::Synchronous,
            max_replans: usize::MAX,
        }
    }
}

/// The evidence of every gate decision of a mode (from the traces), for choosing thresholds.
#[derive(Clone, Debug, Default, Serialize)]
pub struct GateSamples {
    /// Residual Rescaling attempts: cosine and relative fit error.
    pub rr_cos: Vec<f64>,
    pub rr_fit: Vec<f64>,
    /// The same attempts by where they happened: `"<path> s<stage>"` (`+ " anticipatory"` for
    /// a prefix step under the predicted condition) → (cos, fit, reused) of each attempt.
    pub rr_by_step: BTreeMap<String, Vec<(f64, f64, bool)>>,
    /// TaskObservation Rebinding: the score S of every prefix checked, and its components e_m.
    pub or_score: Vec<f64>,
    pub or_components: BTreeMap<String, Vec<f64>>,
}

impl GateSamples {
    fn collect(reports: &[EpisodeReport]) -> Self {
        let mut g = Self::default();
        for event in reports.iter().flat_map(|r| &r.trace) {
            let TraceKind::Decision(d) = &event.kind else { continue };
            match d {
                Decision::Residual {
                    stage,
                    path,
                    anticipatory,
                    decision: decision @ (RrDecision::Reuse { streams, .. } | RrDecision::Recompute { streams, .. }),
                    ..
                } => {
                    let reused = matches!(decision, RrDecision::Reuse { .. });
                    let key = format!("{path} s{stage}{}", if *anticipatory { " anticipatory" } else { "" });
                    for s in streams {
                        g.rr_cos.push(s.cos);
                        g.rr_fit.push(s.fit);
                        g.rr_by_step.entry(key.clone()).or_default().push((s.cos, s.fit, reused));
                    }
                }
                Decision::Rebind(OrDecision::Accept { score, .. } | OrDecision::Reject { score, .. }) => {
                    g.or_score.push(score.score);
                    for c in &score.components {
                        g.or_components.entry(c.name.clone()).or_default().push(c.error);
                    }
                }
                _ => {}
            }
        }
        g
    }

    /// `p`-quantile (0..1, linear interpolation) of a sample; `None` when empty.
    pub fn quantile(values: &[f64], p: f64) -> Option<f64> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        v.sort_by(f64::total_cmp);
        wamachine_stateful::metrics::percentile(&v, p)
    }

    /// Deciles of every recorded quantity.
    pub fn summary(&self) -> Value {
        let q = |v: &[f64]| json!((0..=10).map(|i| Self::quantile(v, i as f64 / 10.0)).collect::<Vec<_>>());
        let comps: serde_json::Map<String, Value> = self.or_components.iter().map(|(k, v)| (k.clone(), q(v))).collect();
        let median = |v: Vec<f64>| Self::quantile(&v, 0.5);
        let by_step: serde_json::Map<String, Value> = self
            .rr_by_step
            .iter()
            .map(|(k, v)| {
                let reused = v.iter().filter(|a| a.2).count();
                let cell = json!({
                    "attempts": v.len(),
                    "reuse_rate": reused as f64 / v.len() as f64,
                    "cos_median": median(v.iter().map(|a| a.0).collect()),
                    "fit_median": median(v.iter().map(|a| a.1).collect()),
                });
                (k.clone(), cell)
            })
            .collect();
        json!({
            "rr_attempts": self.rr_cos.len(),
            "rr_cos_deciles": q(&self.rr_cos),
            "rr_fit_deciles": q(&self.rr_fit),
            "rr_by_step": by_step,
            "or_checks": self.or_score.len(),
            "or_score_deciles": q(&self.or_score),
            "or_component_deciles": comps,
        })
    }
}

/// One mode's result.
#[derive(Clone, Debug, Serialize)]
pub struct ModeResult {
    pub mode: String,
    pub report: ModeReport,
    pub details: ModeDetails,
    #[serde(skip)]
    pub gates: GateSamples,
    pub outcomes: Vec<EpisodeOutcome>,
    /// The runtime's per-episode reports (replan records, traces).
    #[serde(skip)]
    pub episodes: Vec<EpisodeReport>,
    pub seconds: f64,
}

/// A whole evaluation.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub split: Split,
    pub first: u64,
    pub episodes: u64,
    pub modes: Vec<ModeResult>,
}

impl EvalReport {
    /// The bench/eval JSON: `{"model","size","device","dtype","card","modes":{key: {…}}}`, each
    /// mode the [`ModeReport`] fields (with `success_rate`).
    pub fn to_json(&self, size: &str, device: &str, card: &str) -> Value {
        let modes: serde_json::Map<String, Value> =
            self.modes.iter().map(|m| (m.mode.clone(), m.report.to_json())).collect();
        json!({
            "model": "tiny",
            "size": size,
            "device": device,
            "dtype": "f32",
            "card": card,
            "split": self.split,
            "episodes": self.episodes,
            "first_episode": self.first,
            "modes": modes,
        })
    }

    pub fn mode(&self, key: &str) -> Option<&ModeResult> {
        self.modes.iter().find(|m| m.mode == key)
    }
}

/// Runs one mode over the episodes; `progress` sees every finished episode.
pub fn evaluate_mode(
    model: &dyn TrainedModel,
    profile: &Profile,
    mode: Mode,
    opts: &EvalOptions,
    mut progress: impl FnMut(&EpisodeOutcome),
) -> Result<ModeResult, PolicyError> {
    let started = Instant::now();
    let mut policy = model.policy(profile.clone().with_mode(mode), opts.seed)?;
    policy.set_execution(opts.execution);
    policy.set_compare_native(opts.compare_native && mode != Mode::Native);
    let mut env = SimEnv::new(model.task().clone(), opts.split, opts.first);
    let mut reports: Vec<EpisodeReport> = Vec::with_capacity(opts.episodes as usize);
    for episode in 0..opts.episodes {
        reports.push(run_episode(policy.as_mut(), &mut env, episode, opts.max_replans, &mut |_| ())?);
        if let Some(o) = env.outcomes().last() {
            progress(o);
        }
    }
    Ok(ModeResult {
        mode: mode.key().to_string(),
        report: ModeReport::aggregate(&reports),
        details: ModeDetails::aggregate(&reports),
        gates: GateSamples::collect(&reports),
        outcomes: env.outcomes().to_vec(),
        episodes: reports,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Runs every mode of `opts` on the same episodes.
pub fn evaluate(model: &dyn TrainedModel, profile: &Profile, opts: &EvalOptions) -> Result<EvalReport, PolicyError> {
    let modes = opts.modes.iter().map(|&m| evaluate_mode(model, profile, m, opts, |_| ())).collect::<Result<_, _>>()?;
    Ok(EvalReport { split: opts.split, first: opts.first, episodes: opts.episodes, modes })
}
