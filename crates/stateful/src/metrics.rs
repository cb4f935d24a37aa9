//! Metrics (wamachine-profiles.md §6, CONVENTIONS "Names" and "Timing"): per-replan records,
//! per-episode reports, the aggregated mode report with exactly the JSON field names of the
//! bench/eval output, and the DiT clock.
//!
//! Definitions:
//! - **GPU time per replan**: time of the DiT computation (embed, blocks, output head, the
//!   Fast-WAM prefill) measured by a [`DitClock`] — wall-clock on CPU, device events on GPU —
//!   of the foreground, the anticipatory prefix the replan used or rejected, and the fallback.
//!   Solver updates, gates, encoding and readout are outside the spans. A prefix that no replan
//!   consumed (the episode ended) is added to the last replan. Mean = total / replans, first
//!   replans included; p50/p95 by linear interpolation between order statistics.
//! - **Host stages of a replan** (for the O2A breakdown): host time of the model calls outside
//!   the DiT, each followed by a device synchronization so that it covers their device work —
//!   `condition` of the real observation, every `readout`, and for the prefix that fed the
//!   replan the model's ψ and the `condition` of the predicted observation.
//! - **GPU time by branch**: every span is keyed by its branch and [`SpanKind`] (denoising
//!   step or `prepare_branch`); a record's per-branch step and prepare times follow the GPU
//!   time's accounting and sum to it. [`ModeDetails::cost_weighted`] compares a mode's GPU
//!   time with its step layer evaluations priced at native's ms per layer of each branch.
//! - **O2A**: wall time from handing the real observation to the episode to the action chunk
//!   being available (encoding, any wait for the prefix, rebinding, the rest of the replan).
//! - **r_RR** = reused middles / gate attempts. **Skip fraction** = skipped layer evaluations /
//!   dense layer evaluations of *all* denoising steps of every branch (prefixes and the steps
//!   that establish or refresh layer state included; the prefill is not a denoising step). This
//!   all-steps denominator reproduces the paper's Motus figure (RR only on the accepted-prefix
//!   path: 49.3 % acceptance → 10.4 % skip).
//! - **r_OR** = prefixes used / prefixes started; **coverage** = prefixes used / non-initial
//!   replans.
//! - **Layer evaluations per replan** = Σ over DiT steps of (L − skipped) + prefill layers.
//! - **Host reads** inside the loop: gate reads, finiteness flags, the OR score and the action
//!   result; counted per replan.

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::machine::{RefreshReason, ReplanStart, TraceEvent};
use crate::model::ModelSpec;
use crate::profile::Profile;
use crate::safety::NonFiniteEvent;

/// Measures the DiT computation. `begin`/`end` bracket each DiT span inside the loop (no
/// synchronization there), keyed by the branch it computes and its [`SpanKind`]; `take`
/// returns the span times since the last take and may synchronize the device (called at replan
/// boundaries). A CUDA implementation records events on the model's stream in `begin`/`end`
/// and sums their elapsed times by key in `take`.
pub trait DitClock: Send {
    fn begin(&mut self, branch: usize, kind: SpanKind);
    fn end(&mut self);
    fn take(&mut self) -> SpanTimes;
}

/// What a DiT span computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SpanKind {
    /// Part of a denoising step: embed, blocks, output head.
    Step,
    /// A branch's preparation pass (`WamModel::prepare_branch`, e.g. the Fast-WAM prefill).
    Prepare,
}

/// DiT time by span key, in milliseconds. `Σ step_ms + Σ prepare_ms = total_ms` up to float
/// rounding (a failed device clock reports a NaN total).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SpanTimes {
    /// Σ of every span.
    pub total_ms: f64,
    /// Σ of the [`SpanKind::Step`] spans, by branch index.
    pub step_ms: Vec<f64>,
    /// Σ of the [`SpanKind::Prepare`] spans, by branch index.
    pub prepare_ms: Vec<f64>,
}

/// `to[b] += from[b]` for every branch of `from` (`to` grows to `from`'s length).
pub(crate) fn add_by_branch(to: &mut Vec<f64>, from: &[f64]) {
    if to.len() < from.len() {
        to.resize(from.len(), 0.0);
    }
    for (t, f) in to.iter_mut().zip(from) {
        *t += f;
    }
}

impl SpanTimes {
    /// Adds one span of `ms` to its key and to the total.
    pub fn add_span(&mut self, branch: usize, kind: SpanKind, ms: f64) {
        let v = match kind {
            SpanKind::Step => &mut self.step_ms,
            SpanKind::Prepare => &mut self.prepare_ms,
        };
        if v.len() <= branch {
            v.resize(branch + 1, 0.0);
        }
        v[branch] += ms;
        self.total_ms += ms;
    }

    /// At least `n` branches in each list (the branches without spans get 0).
    pub fn with_branches(mut self, n: usize) -> Self {
        for v in [&mut self.step_ms, &mut self.prepare_ms] {
            if v.len() < n {
                v.resize(n, 0.0);
            }
        }
        self
    }

    /// Adds `other`, key by key and total to total.
    pub fn add(&mut self, other: &SpanTimes) {
        add_by_branch(&mut self.step_ms, &other.step_ms);
        add_by_branch(&mut self.prepare_ms, &other.prepare_ms);
        self.total_ms += other.total_ms;
    }
}

/// Wall-clock time of the spans (exact on CPU, where the DiT calls are synchronous).
#[derive(Debug, Default)]
pub struct WallClock {
    started: Option<(Instant, usize, SpanKind)>,
    times: SpanTimes,
}

impl DitClock for WallClock {
    fn begin(&mut self, branch: usize, kind: SpanKind) {
        self.started = Some((Instant::now(), branch, kind));
    }
    fn end(&mut self) {
        if let Some((t, branch, kind)) = self.started.take() {
            self.times.add_span(branch, kind, t.elapsed().as_secs_f64() * 1e3);
        }
    }
    fn take(&mut self) -> SpanTimes {
        std::mem::take(&mut self.times)
    }
}

/// A deterministic clock: every span counts `ms_per_span` to its key (accounting tests).
#[derive(Debug)]
pub struct SpanClock {
    pub ms_per_span: f64,
    open: Option<(usize, SpanKind)>,
    times: SpanTimes,
}

impl SpanClock {
    pub fn new(ms_per_span: f64) -> Self {
        Self { ms_per_span, open: None, times: SpanTimes::default() }
    }
}

impl DitClock for SpanClock {
    fn begin(&mut self, branch: usize, kind: SpanKind) {
        self.open = Some((branch, kind));
    }
    fn end(&mut self) {
        if let Some((branch, kind)) = self.open.take() {
            self.times.add_span(branch, kind, self.ms_per_span);
        }
    }
    fn take(&mut self) -> SpanTimes {
        std::mem::take(&mut self.times)
    }
}

/// How a replan was computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplanPath {
    /// The first replan: native steps from fresh noise.
    First,
    /// A prefix was accepted and continued.
    AcceptedPrefix,
    /// A prefix ran and was rejected; refreshed from the TR init.
    RejectedPrefix,
    /// κ reached κ_max: no prefix, refreshed from the TR init.
    ForcedRefresh,
    /// No prefix (OR off, no forecast): refreshed from the TR init.
    Refresh,
    /// A non-finite value was detected: fresh noise, native steps.
    Fallback,
}

impl ReplanPath {
    pub const ALL: [ReplanPath; 6] = [
        ReplanPath::First,
        ReplanPath::AcceptedPrefix,
        ReplanPath::RejectedPrefix,
        ReplanPath::ForcedRefresh,
        ReplanPath::Refresh,
        ReplanPath::Fallback,
    ];

    /// The JSON name (`first`, `accepted_prefix`, …).
    pub fn key(&self) -> &'static str {
        match self {
            ReplanPath::First => "first",
            ReplanPath::AcceptedPrefix => "accepted_prefix",
            ReplanPath::RejectedPrefix => "rejected_prefix",
            ReplanPath::ForcedRefresh => "forced_refresh",
            ReplanPath::Refresh => "refresh",
            ReplanPath::Fallback => "fallback",
        }
    }
}

impl From<ReplanStart> for ReplanPath {
    fn from(start: ReplanStart) -> Self {
        match start {
            ReplanStart::First => ReplanPath::First,
            ReplanStart::Continue => ReplanPath::AcceptedPrefix,
            ReplanStart::Refresh(RefreshReason::Rejected) => ReplanPath::RejectedPrefix,
            ReplanStart::Refresh(RefreshReason::KappaLimit) => ReplanPath::ForcedRefresh,
            ReplanStart::Refresh(RefreshReason::NonFinite(_)) => ReplanPath::Fallback,
            ReplanStart::Refresh(RefreshReason::OrDisabled | RefreshReason::NoForecast) => ReplanPath::Refresh,
        }
    }
}

/// Counters of one branch within one replan.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BranchCounters {
    /// Denoising steps (DiT calls), anticipatory ones included.
    pub steps: usize,
    /// Of which under a predicted condition.
    pub anticipatory_steps: usize,
    /// `steps × L`.
    pub dense_layers: usize,
    /// Layers reused instead of evaluated: RR's middles (`accepts × (e − s)`), BAC's cached
    /// layers.
    pub skipped_layers: usize,
    pub rr_attempts: usize,
    pub rr_accepts: usize,
    /// Calls of `prepare_branch` (each evaluates `prepare_layers` layers).
    pub prepare_calls: usize,
    pub prepare_layers: usize,
    /// VLA-Cache: token-layer evaluations of the steps with token reuse (tokens × layers) and
    /// how many of them were reused from the cache instead.
    #[serde(default)]
    pub token_layers: usize,
    #[serde(default)]
    pub reused_token_layers: usize,
}

impl BranchCounters {
    /// Layer evaluations: dense − skipped + prepare.
    pub fn layer_evals(&self) -> usize {
        self.dense_layers - self.skipped_layers + self.prepare_layers
    }

    /// Adds `other`, counter by counter.
    pub(crate) fn add(&mut self, other: &BranchCounters) {
        let BranchCounters {
            steps,
            anticipatory_steps,
            dense_layers,
            skipped_layers,
            rr_attempts,
            rr_accepts,
            prepare_calls,
            prepare_layers,
            token_layers,
            reused_token_layers,
        } = other;
        self.steps += steps;
        self.anticipatory_steps += anticipatory_steps;
        self.dense_layers += dense_layers;
        self.skipped_layers += skipped_layers;
        self.rr_attempts += rr_attempts;
        self.rr_accepts += rr_accepts;
        self.prepare_calls += prepare_calls;
        self.prepare_layers += prepare_layers;
        self.token_layers += token_layers;
        self.reused_token_layers += reused_token_layers;
    }
}

/// Everything measured for one replan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplanRecord {
    pub replan: usize,
    pub path: ReplanPath,
    /// Foreground + anticipatory (+ fallback) DiT time.
    pub gpu_ms: f64,
    pub gpu_ms_foreground: f64,
    pub gpu_ms_anticipatory: f64,
    /// Per branch index: DiT time of the branch's step spans and of its prepare spans,
    /// foreground + anticipatory (+ fallback) like `gpu_ms`; together they sum to `gpu_ms`
    /// (up to float rounding).
    #[serde(default)]
    pub gpu_ms_step_by_branch: Vec<f64>,
    #[serde(default)]
    pub gpu_ms_prepare_by_branch: Vec<f64>,
    /// Set by the episode driver.
    pub o2a_ms: Option<f64>,
    /// Host ms of `WamModel::condition` on the real observation.
    #[serde(default)]
    pub encode_ms: f64,
    /// Host ms of `WamModel::readout` (both readouts of a replan that fell back after one).
    #[serde(default)]
    pub readout_ms: f64,
    /// Host ms of the model's ψ (`WamModel::forecast`) for the prefix of this replan; 0 when
    /// the caller supplied the predicted observation.
    #[serde(default)]
    pub anticipatory_forecast_ms: f64,
    /// Host ms of `WamModel::condition` on the predicted observation of this replan's prefix.
    #[serde(default)]
    pub anticipatory_encode_ms: f64,
    pub layer_evals: usize,
    pub branches: Vec<BranchCounters>,
    pub prefix_started: bool,
    pub prefix_used: bool,
    /// The OR consistency score of the prefix, if one was scored.
    pub or_score: Option<f64>,
    /// κ after the replan's decision.
    pub kappa: u32,
    pub host_reads: usize,
    pub non_finite: Vec<NonFiniteEvent>,
    /// Action RMSE against the native replan of the same observation, if compared.
    pub action_rmse_vs_native: Option<f64>,
    /// This (last) record also holds the anticipatory prefix that no replan consumed.
    pub unconsumed_prefix: bool,
    /// Host ms the real observation waited for the anticipatory prefix still running on the
    /// episode's worker (0 when the prefix had finished first, or ran inline).
    #[serde(default)]
    pub prefix_wait_ms: f64,
    /// Host ms of RTC's vector–Jacobian products (the backward passes through the DiT, device
    /// synchronized), outside the DiT clock.
    #[serde(default)]
    pub vjp_ms: f64,
}

impl ReplanRecord {
    pub fn rr_attempts(&self) -> usize {
        self.branches.iter().map(|b| b.rr_attempts).sum()
    }
    pub fn rr_accepts(&self) -> usize {
        self.branches.iter().map(|b| b.rr_accepts).sum()
    }
}

/// The record of one episode.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeReport {
    pub episode: u64,
    pub records: Vec<ReplanRecord>,
    pub trace: Vec<TraceEvent>,
    /// Σ (a − a_native)² and the number of action entries compared.
    pub action_sq_err: f64,
    pub action_count: usize,
    /// From the observation source, if it knows.
    pub success: Option<bool>,
}

impl EpisodeReport {
    /// RMSE of the stateful against the native action chunks of the same observations.
    pub fn action_rmse_vs_native(&self) -> Option<f64> {
        (self.action_count > 0).then(|| (self.action_sq_err / self.action_count as f64).sqrt())
    }

    /// The mode report of this episode alone.
    pub fn mode_report(&self) -> ModeReport {
        ModeReport::aggregate(std::slice::from_ref(self))
    }
}

/// One mode of the bench/eval JSON, field names exactly as CONVENTIONS "Names". Ratios with
/// an empty denominator (no gate attempts, no prefixes, no O2A measurement) are `null`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModeReport {
    pub replans: usize,
    pub gpu_ms_per_replan: f64,
    pub gpu_ms_p50: f64,
    pub gpu_ms_p95: f64,
    pub o2a_ms: Option<f64>,
    pub o2a_ms_p50: Option<f64>,
    pub o2a_ms_p95: Option<f64>,
    pub r_rr: Option<f64>,
    pub skip_fraction: Option<f64>,
    pub r_or: Option<f64>,
    pub coverage: Option<f64>,
    pub layer_evals_per_replan: f64,
    pub action_rmse_vs_native: Option<f64>,
    pub success_rate: Option<f64>,
}

fn ratio(num: usize, den: usize) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

/// Linear-interpolation percentile (`p` in [0, 1]) of unsorted values; `None` if empty.
pub fn percentile(values: &[f64], p: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let h = (v.len() - 1) as f64 * p.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    Some(v[lo] + (h - lo as f64) * (v[hi] - v[lo]))
}

impl ModeReport {
    /// Aggregates episodes: totals over all their replans (not a mean of episode means).
    pub fn aggregate(episodes: &[EpisodeReport]) -> Self {
        let records: Vec<&ReplanRecord> = episodes.iter().flat_map(|e| &e.records).collect();
        let replans = records.len();
        let gpu: Vec<f64> = records.iter().map(|r| r.gpu_ms).collect();
        let o2a: Vec<f64> = records.iter().filter_map(|r| r.o2a_ms).collect();
        let sum = |f: &dyn Fn(&BranchCounters) -> usize| records.iter().flat_map(|r| &r.branches).map(f).sum::<usize>();
        let (attempts, accepts) = (sum(&|b| b.rr_attempts), sum(&|b| b.rr_accepts));
        let (dense, skipped) = (sum(&|b| b.dense_layers), sum(&|b| b.skipped_layers));
        let started = records.iter().filter(|r| r.prefix_started).count();
        let used = records.iter().filter(|r| r.prefix_used).count();
        let non_initial = records.iter().filter(|r| r.replan > 0).count();
        let (sq, n) = episodes.iter().fold((0.0, 0usize), |(s, n), e| (s + e.action_sq_err, n + e.action_count));
        let outcomes: Vec<bool> = episodes.iter().filter_map(|e| e.success).collect();
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        Self {
            replans,
            gpu_ms_per_replan: mean(&gpu).unwrap_or(0.0),
            gpu_ms_p50: percentile(&gpu, 0.5).unwrap_or(0.0),
            gpu_ms_p95: percentile(&gpu, 0.95).unwrap_or(0.0),
            o2a_ms: mean(&o2a),
            o2a_ms_p50: percentile(&o2a, 0.5),
            o2a_ms_p95: percentile(&o2a, 0.95),
            r_rr: ratio(accepts, attempts),
            skip_fraction: ratio(skipped, dense),
            r_or: ratio(used, started),
            coverage: ratio(used, non_initial),
            layer_evals_per_replan: if replans > 0 {
                records.iter().map(|r| r.layer_evals).sum::<usize>() as f64 / replans as f64
            } else {
                0.0
            },
            action_rmse_vs_native: (n > 0).then(|| (sq / n as f64).sqrt()),
            success_rate: (!outcomes.is_empty())
                .then(|| outcomes.iter().filter(|s| **s).count() as f64 / outcomes.len() as f64),
        }
    }

    /// The JSON object of this mode.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("plain numbers serialize")
    }
}

/// Counts beside the mode report (not part of the CONVENTIONS JSON): paths taken, non-finite
/// events by source, host reads, per-branch RR statistics.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ModeDetails {
    pub paths: BTreeMap<String, usize>,
    pub non_finite_events: BTreeMap<String, usize>,
    pub host_reads_per_replan: f64,
    /// Per branch index: (r_RR, skip fraction).
    pub branch_r_rr: Vec<Option<f64>>,
    pub branch_skip_fraction: Vec<Option<f64>>,
    /// Per branch index: layer evaluations per replan (dense − skipped + prepare layers; their
    /// sum is `layer_evals_per_replan`).
    pub branch_layer_evals_per_replan: Vec<f64>,
    /// Per branch index: step layer evaluations per replan (dense − skipped; the prepare layers
    /// left out).
    #[serde(default)]
    pub branch_step_layer_evals_per_replan: Vec<f64>,
    /// Per branch index: DiT ms per replan of the branch's step spans and of its prepare spans
    /// (means over the replans; together they sum to `gpu_ms_per_replan` up to float rounding).
    #[serde(default)]
    pub branch_step_ms_per_replan: Vec<f64>,
    #[serde(default)]
    pub branch_prepare_ms_per_replan: Vec<f64>,
    pub prefixes_started: usize,
    pub prefixes_used: usize,
    /// The observation → action road per replan (means; host ms with the device synchronized
    /// after each stage, DiT ms from the DiT clock).
    #[serde(default)]
    pub road: Road,
    /// RTC's vector–Jacobian products per replan (host ms), beside the DiT time.
    #[serde(default)]
    pub vjp_ms_per_replan: f64,
    /// VLA-Cache: reused / evaluated token-layers over the steps with token reuse.
    #[serde(default)]
    pub token_reuse_fraction: Option<f64>,
}

/// Means per replan of each stage of the road a mode ran: in front of the actions, and beside
/// them (the anticipatory prefix of the next replan).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Road {
    /// `condition` of the real observation (VAE encode, VLM, condition tensors).
    pub encode_ms: f64,
    /// DiT time of the foreground replan.
    pub dit_ms: f64,
    /// Reading the actions (and ψ's sample readout) from the final samples.
    pub readout_ms: f64,
    /// ψ of the prefix: the predicted observation (its VAE decode).
    pub anticipatory_forecast_ms: f64,
    /// `condition` of the predicted observation.
    pub anticipatory_encode_ms: f64,
    /// DiT time of the anticipatory prefix.
    pub anticipatory_dit_ms: f64,
}

impl Road {
    fn aggregate(records: &[&ReplanRecord]) -> Self {
        let n = records.len().max(1) as f64;
        let mean = |f: &dyn Fn(&ReplanRecord) -> f64| records.iter().map(|r| f(r)).sum::<f64>() / n;
        Self {
            encode_ms: mean(&|r| r.encode_ms),
            dit_ms: mean(&|r| r.gpu_ms_foreground),
            readout_ms: mean(&|r| r.readout_ms),
            anticipatory_forecast_ms: mean(&|r| r.anticipatory_forecast_ms),
            anticipatory_encode_ms: mean(&|r| r.anticipatory_encode_ms),
            anticipatory_dit_ms: mean(&|r| r.gpu_ms_anticipatory),
        }
    }
}

impl ModeDetails {
    pub fn aggregate(episodes: &[EpisodeReport]) -> Self {
        let records: Vec<&ReplanRecord> = episodes.iter().flat_map(|e| &e.records).collect();
        let mut d = ModeDetails::default();
        for r in &records {
            let key =
                serde_json::to_value(r.path).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
            *d.paths.entry(key).or_default() += 1;
            for ev in &r.non_finite {
                let key = serde_json::to_value(ev.source)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default();
                *d.non_finite_events.entry(key).or_default() += 1;
            }
        }
        let n_branches = records.iter().map(|r| r.branches.len()).max().unwrap_or(0);
        for b in 0..n_branches {
            let get = |f: &dyn Fn(&BranchCounters) -> usize| {
                records.iter().filter_map(|r| r.branches.get(b)).map(f).sum::<usize>()
            };
            d.branch_r_rr.push(ratio(get(&|c| c.rr_accepts), get(&|c| c.rr_attempts)));
            d.branch_skip_fraction.push(ratio(get(&|c| c.skipped_layers), get(&|c| c.dense_layers)));
            let n = records.len().max(1) as f64;
            d.branch_layer_evals_per_replan.push(get(&|c| c.layer_evals()) as f64 / n);
            d.branch_step_layer_evals_per_replan.push(get(&|c| c.dense_layers - c.skipped_layers) as f64 / n);
            let ms =
                |f: &dyn Fn(&ReplanRecord) -> &Vec<f64>| records.iter().filter_map(|r| f(r).get(b)).sum::<f64>() / n;
            d.branch_step_ms_per_replan.push(ms(&|r| &r.gpu_ms_step_by_branch));
            d.branch_prepare_ms_per_replan.push(ms(&|r| &r.gpu_ms_prepare_by_branch));
        }
        if !records.is_empty() {
            d.host_reads_per_replan = records.iter().map(|r| r.host_reads).sum::<usize>() as f64 / records.len() as f64;
        }
        d.prefixes_started = records.iter().filter(|r| r.prefix_started).count();
        d.prefixes_used = records.iter().filter(|r| r.prefix_used).count();
        d.road = Road::aggregate(&records);
        d.vjp_ms_per_replan = records.iter().map(|r| r.vjp_ms).sum::<f64>() / records.len().max(1) as f64;
        let tokens =
            |f: &dyn Fn(&BranchCounters) -> usize| records.iter().flat_map(|r| &r.branches).map(f).sum::<usize>();
        d.token_reuse_fraction = ratio(tokens(&|c| c.reused_token_layers), tokens(&|c| c.token_layers));
        d
    }
}

/// GPU time against the executed layer evaluations weighted by what a layer of each branch
/// costs, a native run of the same bench being the cost reference: whether GPU time per replan
/// tracks the executed layer evaluations, branch by branch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CostWeighted {
    /// Σ over branches of (native step ms per step layer evaluation × this mode's step layer
    /// evaluations) + this mode's prepare ms, per replan.
    pub expected_ms_per_replan: f64,
    /// This mode's DiT ms per replan (Σ of its step and prepare ms).
    pub measured_ms_per_replan: f64,
    /// measured / expected − 1.
    pub excess: f64,
    /// Per branch: step ms per replan / native's (`None` where native has none).
    pub branch_step_ms_vs_native: Vec<Option<f64>>,
    /// Per branch: step layer evaluations per replan / native's (`None` where native has none).
    pub branch_step_layers_vs_native: Vec<Option<f64>>,
}

impl ModeDetails {
    /// The cost-weighted check of this mode against `native`; `None` where a branch ran step
    /// layers that native did not (no cost per layer) or nothing is expected.
    pub fn cost_weighted(&self, native: &ModeDetails) -> Option<CostWeighted> {
        let n = self.branch_step_layer_evals_per_replan.len();
        let at = |v: &[f64], b: usize| v.get(b).copied().unwrap_or(0.0);
        let mut expected = 0.0;
        let (mut ms_vs, mut layers_vs) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for b in 0..n {
            let layers = at(&self.branch_step_layer_evals_per_replan, b);
            let (native_layers, native_ms) =
                (at(&native.branch_step_layer_evals_per_replan, b), at(&native.branch_step_ms_per_replan, b));
            if native_layers > 0.0 {
                expected += native_ms / native_layers * layers;
            } else if layers > 0.0 {
                return None;
            }
            expected += at(&self.branch_prepare_ms_per_replan, b);
            let vs = |x: f64, native: f64| (native > 0.0).then(|| x / native);
            ms_vs.push(vs(at(&self.branch_step_ms_per_replan, b), native_ms));
            layers_vs.push(vs(layers, native_layers));
        }
        let measured: f64 = self.branch_step_ms_per_replan.iter().chain(&self.branch_prepare_ms_per_replan).sum();
        (expected > 0.0).then(|| CostWeighted {
            expected_ms_per_replan: expected,
            measured_ms_per_replan: measured,
            excess: measured / expected - 1.0,
            branch_step_ms_vs_native: ms_vs,
            branch_step_layers_vs_native: layers_vs,
        })
    }
}

/// Layer evaluations the profile's step table predicts for the paths the replans took and the
/// observed RR acceptances: per branch, steps(path) × L − accepts × (e − s) + prefill layers.
/// Steps per path: first/fallback `stages`; accepted prefix `prefix + rebound` (from stage 0
/// with TR off: `stages`); rejected prefix the anticipatory steps (`prefix`, or
/// `entry + prefix` with TR off; none for a branch without prefix steps) plus a refresh; refresh `refresh` (`stages` with TR off). A
/// fallback's partial work before the detection is not predictable: replans with a fallback
/// make the prediction `None`. An unconsumed prefix adds its anticipatory steps.
pub fn predicted_layer_evals(profile: &Profile, spec: &ModelSpec, records: &[ReplanRecord]) -> Option<usize> {
    let tr = profile.mechanisms.tr;
    let mut total = 0;
    for r in records {
        for (b, (bp, bs)) in profile.branch.iter().zip(&spec.branches).enumerate() {
            let refresh = if tr { bp.steps.refresh } else { bp.stages };
            // Branches without prefix steps take no part in a prefix (TR on or off).
            let anticipatory = match (bp.steps.prefix, tr) {
                (0, _) => 0,
                (a, true) => a,
                (_, false) => bp.rebind_stage(),
            };
            let steps = match r.path {
                ReplanPath::First => bp.stages,
                ReplanPath::Fallback => return None,
                ReplanPath::AcceptedPrefix => {
                    if tr {
                        bp.steps.prefix + bp.steps.rebound
                    } else {
                        bp.stages
                    }
                }
                ReplanPath::RejectedPrefix => anticipatory + refresh,
                ReplanPath::ForcedRefresh | ReplanPath::Refresh => refresh,
            };
            let split = bp.layer_split();
            let accepts = r.branches.get(b).map_or(0, |c| c.rr_accepts);
            let prefills = if bs.prepare_layers > 0 {
                // Once per replan, and once more inside a rejected prefix that ran this branch.
                1 + usize::from(r.path == ReplanPath::RejectedPrefix && bp.steps.prefix > 0)
            } else {
                0
            };
            let (steps, prefills) = if r.unconsumed_prefix && bp.steps.prefix > 0 {
                (steps + anticipatory, prefills + usize::from(bs.prepare_layers > 0))
            } else {
                (steps, prefills)
            };
            total += steps * split.num_layers() - accepts * split.skipped_on_reuse() + prefills * bs.prepare_layers;
        }
    }
    Some(total)
}

/// Layer evaluations of native replans: Σ branches (stages × L + prefill layers) per replan.
pub fn native_layer_evals_per_replan(profile: &Profile, spec: &ModelSpec) -> usize {
    profile
        .branch
        .iter()
        .zip(&spec.branches)
        .map(|(bp, bs)| bp.stages * bp.layer_split().num_layers() + bs.prepare_layers)
        .sum()
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    fn record(replan: usize, gpu: f64, prefix: (bool, bool), rr: (usize, usize, usize, usize)) -> ReplanRecord {
        ReplanRecord {
            replan,
            path: ReplanPath::First,
            gpu_ms: gpu,
            gpu_ms_foreground: gpu,
            gpu_ms_anticipatory: 0.0,
            gpu_ms_step_by_branch: vec![gpu],
            gpu_ms_prepare_by_branch: vec![0.0],
            o2a_ms: Some(gpu * 2.0),
            encode_ms: 0.0,
            readout_ms: 0.0,
            anticipatory_forecast_ms: 0.0,
            anticipatory_encode_ms: 0.0,
            layer_evals: 10,
            branches: vec![BranchCounters {
                steps: 1,
                anticipatory_steps: 0,
                dense_layers: rr.2,
                skipped_layers: rr.3,
                rr_attempts: rr.0,
                rr_accepts: rr.1,
                prepare_calls: 0,
                prepare_layers: 0,
                token_layers: 0,
                reused_token_layers: 0,
            }],
            prefix_started: prefix.0,
            prefix_used: prefix.1,
            or_score: None,
            kappa: 0,
            host_reads: 3,
            non_finite: vec![],
            action_rmse_vs_native: None,
            unconsumed_prefix: false,
            prefix_wait_ms: 0.0,
            vjp_ms: 0.0,
        }
    }

    #[test]
    fn path_keys_are_the_json_names() {
        for path in ReplanPath::ALL {
            assert_eq!(serde_json::to_value(path).unwrap(), path.key());
        }
    }

    #[test]
    fn percentiles_interpolate() {
        let v = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(percentile(&v, 0.5), Some(2.5));
        assert_eq!(percentile(&v, 0.0), Some(1.0));
        assert_eq!(percentile(&v, 1.0), Some(4.0));
        assert!((percentile(&v, 0.95).unwrap() - 3.85).abs() < 1e-12);
        assert_eq!(percentile(&[], 0.5), None);
    }

    #[test]
    fn aggregate_and_json_names() {
        let ep = EpisodeReport {
            episode: 0,
            records: vec![
                record(0, 10.0, (false, false), (4, 2, 100, 40)),
                record(1, 4.0, (true, true), (2, 2, 60, 40)),
                record(2, 6.0, (true, false), (2, 0, 80, 0)),
            ],
            trace: vec![],
            action_sq_err: 8.0,
            action_count: 2,
            success: Some(true),
        };
        let m = ep.mode_report();
        assert_eq!(m.replans, 3);
        assert!((m.gpu_ms_per_replan - 20.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.gpu_ms_p50, 6.0);
        assert_eq!(m.r_rr, Some(0.5));
        assert_eq!(m.skip_fraction, Some(80.0 / 240.0));
        assert_eq!(m.r_or, Some(0.5));
        assert_eq!(m.coverage, Some(0.5));
        assert_eq!(m.action_rmse_vs_native, Some(2.0));
        assert_eq!(m.success_rate, Some(1.0));
        assert_eq!(m.o2a_ms_p50, Some(12.0));
        let json = m.to_json();
        let keys: Vec<&str> = json.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        let mut want = vec![
            "replans",
            "gpu_ms_per_replan",
            "gpu_ms_p50",
            "gpu_ms_p95",
            "o2a_ms",
            "o2a_ms_p50",
            "o2a_ms_p95",
            "r_rr",
            "skip_fraction",
            "r_or",
            "coverage",
            "layer_evals_per_replan",
            "action_rmse_vs_native",
            "success_rate",
        ];
        want.sort();
        let mut keys = keys;
        keys.sort();
        assert_eq!(keys, want);
        // Undefined ratios are null.
        let native = EpisodeReport { records: vec![record(0, 1.0, (false, false), (0, 0, 10, 0))], ..ep };
        let j = native.mode_report().to_json();
        assert!(j["r_rr"].is_null() && j["r_or"].is_null() && j["coverage"].is_null());
    }

    #[test]
    fn clocks() {
        let mut c = SpanClock::new(2.0);
        c.begin(0, SpanKind::Step);
        c.end();
        c.end(); // unmatched end does not count
        c.begin(0, SpanKind::Step);
        c.end();
        assert_eq!(c.take().total_ms, 4.0);
        assert_eq!(c.take(), SpanTimes::default());
        let mut w = WallClock::default();
        w.begin(1, SpanKind::Prepare);
        std::thread::sleep(Duration::from_millis(2));
        w.end();
        w.end();
        let t = w.take();
        assert!(t.total_ms >= 2.0);
        assert_eq!((t.step_ms.as_slice(), t.prepare_ms.len()), (&[][..], 2));
        assert_eq!((t.prepare_ms[0], t.prepare_ms[1]), (0.0, t.total_ms));
        assert_eq!(w.take().total_ms, 0.0);
    }

    /// Every span lands in its (branch, kind) and the split sums to the total.
    #[test]
    fn span_clock_splits_by_branch_and_kind() {
        let mut c = SpanClock::new(1.5);
        let spans = [
            (1, SpanKind::Prepare),
            (1, SpanKind::Step),
            (1, SpanKind::Step),
            (0, SpanKind::Step),
            (2, SpanKind::Step),
        ];
        for (b, k) in spans {
            c.begin(b, k);
            c.end();
        }
        let t = c.take();
        assert_eq!(t.step_ms, vec![1.5, 3.0, 1.5]);
        assert_eq!(t.prepare_ms, vec![0.0, 1.5]);
        assert_eq!(t.total_ms, 7.5);
        assert_eq!(t.step_ms.iter().chain(&t.prepare_ms).sum::<f64>(), t.total_ms);
        // Adding keeps the keys; padding adds empty branches only.
        let mut sum = SpanTimes::default().with_branches(4);
        sum.add(&t);
        sum.add(&t);
        assert_eq!(sum.step_ms, vec![3.0, 6.0, 3.0, 0.0]);
        assert_eq!(sum.prepare_ms, vec![0.0, 3.0, 0.0, 0.0]);
        assert_eq!(sum.total_ms, 15.0);
        // A failed clock's NaN total carries over.
        sum.add(&SpanTimes { total_ms: f64::NAN, ..Default::default() });
        assert!(sum.total_ms.is_nan());
    }

    fn branch_record(step_ms: [f64; 2], prepare_ms: [f64; 2], dense: [usize; 2], skipped: [usize; 2]) -> ReplanRecord {
        let mut r = record(0, 0.0, (false, false), (0, 0, 0, 0));
        r.gpu_ms = step_ms.iter().chain(&prepare_ms).sum();
        r.gpu_ms_step_by_branch = step_ms.to_vec();
        r.gpu_ms_prepare_by_branch = prepare_ms.to_vec();
        r.branches = (0..2)
            .map(|b| BranchCounters {
                dense_layers: dense[b],
                skipped_layers: skipped[b],
                prepare_layers: 30 * b,
                prepare_calls: b,
                ..Default::default()
            })
            .collect();
        r
    }

    fn episode_of(records: Vec<ReplanRecord>) -> EpisodeReport {
        EpisodeReport { episode: 0, records, trace: vec![], action_sq_err: 0.0, action_count: 0, success: None }
    }

    #[test]
    fn details_split_time_and_step_layers_by_branch() {
        let ep = episode_of(vec![
            branch_record([30.0, 12.0], [0.0, 8.0], [300, 300], [0, 0]),
            branch_record([10.0, 2.0], [0.0, 9.0], [150, 90], [50, 30]),
        ]);
        let d = ModeDetails::aggregate(std::slice::from_ref(&ep));
        assert_eq!(d.branch_step_ms_per_replan, vec![20.0, 7.0]);
        assert_eq!(d.branch_prepare_ms_per_replan, vec![0.0, 8.5]);
        assert_eq!(d.branch_step_layer_evals_per_replan, vec![200.0, 180.0]);
        assert_eq!(d.branch_layer_evals_per_replan, vec![200.0, 210.0]);
        let m = ep.mode_report();
        let split: f64 = d.branch_step_ms_per_replan.iter().chain(&d.branch_prepare_ms_per_replan).sum();
        assert_eq!(split, m.gpu_ms_per_replan);
        // Records without per-branch times (their serde defaults) count as 0.
        let mut old = ep.records[0].clone();
        old.gpu_ms_step_by_branch.clear();
        old.gpu_ms_prepare_by_branch.clear();
        let d = ModeDetails::aggregate(&[episode_of(vec![old])]);
        assert_eq!((d.branch_step_ms_per_replan, d.branch_prepare_ms_per_replan), (vec![0.0, 0.0], vec![0.0, 0.0]));
    }

    #[test]
    fn road_means_each_stage_over_the_replans() {
        let mut a = record(0, 30.0, (false, false), (0, 0, 0, 0));
        (a.gpu_ms_foreground, a.encode_ms, a.readout_ms) = (30.0, 12.0, 1.0);
        let mut b = record(1, 50.0, (true, true), (0, 0, 0, 0));
        (b.gpu_ms_foreground, b.gpu_ms_anticipatory, b.encode_ms, b.readout_ms) = (20.0, 30.0, 8.0, 3.0);
        (b.anticipatory_forecast_ms, b.anticipatory_encode_ms) = (40.0, 6.0);
        let road = ModeDetails::aggregate(&[episode_of(vec![a, b])]).road;
        assert_eq!(
            road,
            Road {
                encode_ms: 10.0,
                dit_ms: 25.0,
                readout_ms: 2.0,
                anticipatory_forecast_ms: 20.0,
                anticipatory_encode_ms: 3.0,
                anticipatory_dit_ms: 15.0,
            }
        );
        assert_eq!(ModeDetails::aggregate(&[]).road, Road::default());
    }

    /// Numbers of a Fast-WAM cost-weighted check on the GPU: video layer 0.282 ms,
    /// action layer 0.117 ms, prefill 8.6 ms; stateful 101.5 video and 82.2 action step layers.
    #[test]
    fn cost_weighted_expectation() {
        let details = |step_ms: [f64; 2], prepare: f64, layers: [f64; 2]| ModeDetails {
            branch_step_ms_per_replan: step_ms.to_vec(),
            branch_prepare_ms_per_replan: vec![0.0, prepare],
            branch_step_layer_evals_per_replan: layers.to_vec(),
            ..Default::default()
        };
        let native = details([300.0 * 0.282, 300.0 * 0.117], 8.6, [300.0, 300.0]);
        let stateful = details([101.5 * 0.282 * 1.1, 82.2 * 0.117 * 1.05], 8.6, [101.5, 82.2]);
        let c = stateful.cost_weighted(&native).unwrap();
        let expected = 101.5 * 0.282 + 82.2 * 0.117 + 8.6;
        assert!((c.expected_ms_per_replan - expected).abs() < 1e-9, "{c:?}");
        let measured = 101.5 * 0.282 * 1.1 + 82.2 * 0.117 * 1.05 + 8.6;
        assert!((c.measured_ms_per_replan - measured).abs() < 1e-9);
        assert!((c.excess - (measured / expected - 1.0)).abs() < 1e-12);
        let r = |v: &[Option<f64>], b: usize| v[b].unwrap();
        assert!((r(&c.branch_step_ms_vs_native, 0) - 101.5 / 300.0 * 1.1).abs() < 1e-12);
        assert!((r(&c.branch_step_ms_vs_native, 1) - 82.2 / 300.0 * 1.05).abs() < 1e-12);
        assert!((r(&c.branch_step_layers_vs_native, 0) - 101.5 / 300.0).abs() < 1e-12);
        // Native against itself: no excess.
        assert!(native.cost_weighted(&native).unwrap().excess.abs() < 1e-12);
        // Step layers of a branch native never ran have no cost per layer.
        let none = details([0.0, 1.0], 0.0, [0.0, 10.0]);
        assert_eq!(none.cost_weighted(&details([5.0, 0.0], 0.0, [10.0, 0.0])), None);
    }
}
