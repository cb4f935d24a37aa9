//! The counters of the replan being built, its anticipatory prefix included, and the
//! [`ReplanRecord`] they become.

use crate::machine::RrDecision;
use crate::metrics::{add_by_branch, BranchCounters, ReplanPath, ReplanRecord, SpanTimes};
use crate::safety::NonFiniteEvent;

/// Counters of the replan being built (its prefix included).
#[derive(Clone, Debug, Default)]
pub(super) struct Tally {
    pub branches: Vec<BranchCounters>,
    pub host_reads: usize,
    /// DiT time of the prefix (and of a failed prefix's work).
    pub gpu_anticipatory: SpanTimes,
    /// Host time of the real observation's `condition`.
    pub encode_ms: f64,
    /// Host time of every `readout` of the replan.
    pub readout_ms: f64,
    /// Host time of the model's ψ for the prefix.
    pub anticipatory_forecast_ms: f64,
    /// Host time of the predicted observation's `condition`.
    pub anticipatory_encode_ms: f64,
    pub non_finite: Vec<NonFiniteEvent>,
    pub prefix_started: bool,
    /// Host time of RTC's vector–Jacobian products.
    pub vjp_ms: f64,
}

impl Tally {
    pub fn new(branches: usize) -> Self {
        Self { branches: vec![BranchCounters::default(); branches], ..Default::default() }
    }

    /// One finished denoising step of `branch`: `layers` dense, `skipped` of them reused.
    pub fn count_step(&mut self, branch: usize, anticipatory: bool, layers: usize, skipped: usize) {
        let c = &mut self.branches[branch];
        c.steps += 1;
        c.anticipatory_steps += usize::from(anticipatory);
        c.dense_layers += layers;
        c.skipped_layers += skipped;
    }

    /// VLA-Cache's token reuse of one step of `branch`: `tokens` rows through `layers` layers,
    /// `reused` rows reused in each.
    pub fn count_tokens(&mut self, branch: usize, tokens: usize, layers: usize, reused: usize) {
        let c = &mut self.branches[branch];
        c.token_layers += tokens * layers;
        c.reused_token_layers += reused * layers;
    }

    /// One RR gate of `branch` that decided.
    pub fn count_gate(&mut self, branch: usize, decision: &RrDecision) {
        let c = &mut self.branches[branch];
        c.rr_attempts += 1;
        c.rr_accepts += usize::from(matches!(decision, RrDecision::Reuse { .. }));
    }

    /// One `prepare_branch` of `branch` evaluating `layers` layers.
    pub fn count_prepare(&mut self, branch: usize, layers: usize) {
        let c = &mut self.branches[branch];
        c.prepare_calls += 1;
        c.prepare_layers += layers;
    }

    /// The record of the finished replan: the foreground DiT time plus the prefix's.
    pub fn into_record(
        self,
        replan: usize,
        path: ReplanPath,
        or_score: Option<f64>,
        kappa: u32,
        foreground: SpanTimes,
    ) -> ReplanRecord {
        let gpu_ms_foreground = foreground.total_ms;
        let mut times = foreground.with_branches(self.branches.len());
        times.add(&self.gpu_anticipatory);
        ReplanRecord {
            replan,
            path,
            gpu_ms: times.total_ms,
            gpu_ms_foreground,
            gpu_ms_anticipatory: self.gpu_anticipatory.total_ms,
            gpu_ms_step_by_branch: times.step_ms,
            gpu_ms_prepare_by_branch: times.prepare_ms,
            o2a_ms: None,
            encode_ms: self.encode_ms,
            readout_ms: self.readout_ms,
            anticipatory_forecast_ms: self.anticipatory_forecast_ms,
            anticipatory_encode_ms: self.anticipatory_encode_ms,
            layer_evals: self.branches.iter().map(|b| b.layer_evals()).sum(),
            branches: self.branches,
            prefix_started: self.prefix_started,
            prefix_used: path == ReplanPath::AcceptedPrefix,
            or_score,
            kappa,
            host_reads: self.host_reads,
            non_finite: self.non_finite,
            action_rmse_vs_native: None,
            unconsumed_prefix: false,
            prefix_wait_ms: 0.0,
            vjp_ms: self.vjp_ms,
        }
    }

    /// Adds the prefix that no replan consumed (the episode ended) to the episode's last record.
    pub fn add_unconsumed_to(self, last: &mut ReplanRecord) {
        let unconsumed = &self.gpu_anticipatory;
        last.gpu_ms += unconsumed.total_ms;
        last.gpu_ms_anticipatory += unconsumed.total_ms;
        add_by_branch(&mut last.gpu_ms_step_by_branch, &unconsumed.step_ms);
        add_by_branch(&mut last.gpu_ms_prepare_by_branch, &unconsumed.prepare_ms);
        last.anticipatory_forecast_ms += self.anticipatory_forecast_ms;
        last.anticipatory_encode_ms += self.anticipatory_encode_ms;
        last.host_reads += self.host_reads;
        last.vjp_ms += self.vjp_ms;
        for (c, p) in last.branches.iter_mut().zip(&self.branches) {
            c.add(p);
        }
        last.layer_evals = last.branches.iter().map(|b| b.layer_evals()).sum();
        last.non_finite.extend(self.non_finite);
        last.unconsumed_prefix = self.prefix_started;
    }
}
