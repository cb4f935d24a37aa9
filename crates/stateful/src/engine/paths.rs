//! The branch trajectories of each path of a replan: its initial latents (fresh noise or the TR
//! init), the prefix up to the rebinding stage, its continuation under the real condition, and
//! the branches run to the end after their `prepare_branch`.

use candle_core::Tensor;
use wamachine_core::Hidden;
use wamachine_solver::{History, Solver, SolverState};

use super::{Ctx, Engine, Step, Tally};
use crate::error::{During, EngineError};
use crate::machine::PathKind;
use crate::metrics::SpanKind;
use crate::model::{BranchSample, Observation, WamModel};
use crate::residual_rescale::LayerState;
use crate::safety::{finite_flags, NonFiniteSource};
use crate::trajectory_remap;

/// The initial latents of one replan (per branch, per track) and their stages.
#[derive(Clone, Debug)]
pub(super) struct ReplanInit {
    pub latents: Vec<Vec<Tensor>>,
    pub stages: Vec<usize>,
}

/// One branch trajectory in progress.
pub(super) struct BranchRun {
    pub branch: usize,
    pub path: PathKind,
    pub solvers: Vec<Box<dyn Solver>>,
    pub states: Vec<SolverState>,
    /// (p_a, R_a) of the path's last full step.
    pub layer: Option<LayerState>,
    /// x_r per track, once the trajectory entered the retain stage.
    pub captured: Vec<Option<Tensor>>,
    /// Whether Residual Rescaling runs on this trajectory.
    pub rr: bool,
    /// BAC: the residual of each layer segment (at its first layer) while a later stage reuses it.
    pub bac: Vec<Option<Hidden>>,
}

impl BranchRun {
    pub fn stage(&self) -> usize {
        self.states[0].stage()
    }

    /// The final samples of every track.
    pub fn sample(&self) -> Step<BranchSample> {
        let tracks = self
            .solvers
            .iter()
            .zip(&self.states)
            .map(|(s, st)| s.sample(st))
            .collect::<std::result::Result<Vec<_>, _>>()
            .during("sample")?;
        Ok(BranchSample { tracks })
    }
}

/// The retained anticipatory prefix of the next replan.
pub(super) struct PrefixRun {
    pub predicted: Observation,
    pub init: ReplanInit,
    pub runs: Vec<BranchRun>,
}

impl<M: WamModel> Engine<M> {
    /// The prefix of replan `ctx.replan` under the predicted condition: from the TR init (fresh
    /// noise with TR off), every branch with prefix steps up to its rebinding stage.
    pub(super) fn run_prefix(
        &mut self,
        predicted: Observation,
        mut cond: M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<PrefixRun> {
        let init = self.make_init(&cond, ctx, tally, !self.profile.mechanisms.tr)?;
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
                samples.push(run.sample()?);
            }
            runs.push(run);
        }
        #[cfg(feature = "faults")]
        self.corrupt_prefix_states(ctx, &mut runs)?;
        Ok(PrefixRun { predicted, init, runs })
    }

    /// Accepted prefix: check the retained states, rebind every prefix branch to the real
    /// condition, finish it, then run the remaining branches from the TR init.
    pub(super) fn run_continue(
        &mut self,
        prefix: PrefixRun,
        cond: &mut M::Condition,
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<Vec<BranchRun>> {
        let PrefixRun { init, mut runs, .. } = prefix;
        self.check_retained_states(&runs, ctx, tally)?;
        let mut samples = Vec::new();
        for run in &mut runs {
            self.rebind(run, cond)?;
            let stages = self.profile.branch[run.branch].stages;
            self.advance(run, cond, stages, ctx, tally)?;
            samples.push(run.sample()?);
        }
        self.finish_branches(runs, samples, cond, &init, PathKind::Prefix, ctx, tally)
    }

    /// A refresh from the TR init: the rejected prefix's (same noise, same init) or a new one.
    pub(super) fn run_refresh(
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
    pub(super) fn run_fresh(&mut self, cond: &mut M::Condition, ctx: Ctx, tally: &mut Tally) -> Step<Vec<BranchRun>> {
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
            samples.push(run.sample()?);
            runs.push(run);
        }
        Ok(runs)
    }

    /// The initial latents of replan `ctx.replan`: ε from its own generator for every track,
    /// then fresh `σ_0·ε` at stage 0 (`fresh`), or the TR init at the entry stage
    /// `x = A(x̄) + σ_b0·A(d)` on M (one read checks the x̄ and d it used).
    fn make_init(&self, cond: &M::Condition, ctx: Ctx, tally: &mut Tally, fresh: bool) -> Step<ReplanInit> {
        let spec = self.model.spec();
        let mut noise = self.key.replan_noise(ctx.replan);
        let mut latents = Vec::new();
        let mut stages = Vec::new();
        let mut used: Vec<(usize, usize, NonFiniteSource, &Tensor)> = Vec::new();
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
                        used.push((b, k, NonFiniteSource::Endpoint, &r.endpoint));
                        used.push((b, k, NonFiniteSource::Direction, &r.direction));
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
            let tensors: Vec<&Tensor> = used.iter().map(|u| u.3).collect();
            let flags = finite_flags(&tensors).during("finiteness of x̄, d")?;
            tally.host_reads += 1;
            if let Some(i) = flags.iter().position(|ok| !ok) {
                let (b, k, source, _) = used[i];
                return Err(ctx.non_finite(source, Some(b), Some(k), Some(stages[b])));
            }
        }
        Ok(ReplanInit { latents, stages })
    }

    /// A trajectory of branch `b` on `path` from its initial latents, RR on where the profile
    /// lists the path.
    pub(super) fn start_run(
        &self,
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
                let reason = format!(
                    "branch {b} track {k}: the solver has {} stages, the profile {stages}",
                    solver.schedule().num_stages()
                );
                return Err(EngineError::Mismatch { model: self.model.spec().id.clone(), reason }.into());
            }
            let state = solver.start(&init.latents[b][k], init.stages[b]).during("solver start")?;
            captured.push((state.stage() == retain).then(|| state.latent().clone()));
            solvers.push(solver);
            states.push(state);
        }
        Ok(BranchRun { branch: b, path, solvers, states, layer: None, captured, rr, bac: Vec::new() })
    }

    /// Resumes a retained prefix trajectory under the real condition: new solvers (their
    /// post-step hook bound to it) continue the retained states; the layer state carries over
    /// unless `rr.reset_on_rebind`.
    fn rebind(&self, run: &mut BranchRun, cond: &M::Condition) -> Step<()> {
        let (b, retain) = (run.branch, self.profile.branch[run.branch].retain_stage);
        for k in 0..run.states.len() {
            let solver = self.model.solver(b, k, cond).map_err(|e| self.model_err("solver", e))?;
            let state = solver.resume(run.states[k].clone()).during("resume at rebinding")?;
            if state.stage() == retain {
                run.captured[k] = Some(state.latent().clone());
            }
            run.states[k] = state;
            run.solvers[k] = solver;
        }
        if self.profile.rr.reset_on_rebind {
            run.layer = None;
        }
        Ok(())
    }

    /// `prepare_branch` of branch `b` inside a DiT span of its own.
    pub(super) fn prepare(
        &mut self,
        b: usize,
        cond: &mut M::Condition,
        earlier: &[BranchSample],
        ctx: Ctx,
        tally: &mut Tally,
    ) -> Step<()> {
        self.begin_span(ctx, b, SpanKind::Prepare);
        let prepared = self.model.prepare_branch(b, cond, earlier);
        self.end_span(ctx);
        prepared.map_err(|e| self.model_err("prepare branch", e))?;
        tally.count_prepare(b, self.model.spec().branches[b].prepare_layers);
        Ok(())
    }

    /// Denoising steps until the trajectory reaches stage `until`.
    pub(super) fn advance(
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

    /// Finiteness of retained prefix states (latent and history x0) before rebinding.
    fn check_retained_states(&self, runs: &[BranchRun], ctx: Ctx, tally: &mut Tally) -> Step<()> {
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
        let tensors: Vec<&Tensor> = checks.iter().map(|c| c.2).collect();
        let flags = finite_flags(&tensors).during("finiteness of the retained prefix")?;
        tally.host_reads += 1;
        if let Some(i) = flags.iter().position(|ok| !ok) {
            let (b, k, _) = checks[i];
            let stage = runs.iter().find(|r| r.branch == b).map(|r| r.stage());
            return Err(ctx.non_finite(NonFiniteSource::SolverHistory, Some(b), Some(k), stage));
        }
        Ok(())
    }
}
