//! The engine against the synthetic models of `common`: equality with native, the layer
//! accounting, forced rates, concurrency, rebinding, host reads, DiT time, NaN safety.

mod common;

use common::*;
use wamachine_stateful::metrics::{native_layer_evals_per_replan, predicted_layer_evals};
use wamachine_stateful::safety::During;
use wamachine_stateful::*;

fn profile(text: &str, overrides: &[&str]) -> Profile {
    let mut p = Profile::from_profile_toml(text).unwrap();
    p.apply_overrides(overrides.iter().copied()).unwrap();
    p
}

struct Run {
    report: EpisodeReport,
    seen: Vec<Observation>,
    executed: Vec<Vec<f32>>,
}

fn run<M: WamModel>(model: M, p: Profile, horizon: usize, cfg: EpisodeConfig) -> Run {
    let engine = Engine::new(model, p).unwrap();
    let mut env = env_for(engine.model().spec(), horizon);
    let (_engine, report) = Episode::run(engine, &mut env, cfg).unwrap();
    Run { report, seen: env.observations, executed: env.executed }
}

fn assert_native<M: WamModel>(native: &M, run: &Run, cfg: &EpisodeConfig) {
    assert_eq!(run.executed.len(), run.report.records.len());
    for (t, (obs, got)) in run.seen.iter().zip(&run.executed).enumerate() {
        let want = native_actions(native, obs, cfg.seed, cfg.episode, t);
        assert_eq!(got, &want, "replan {t}: stateful ≠ native");
    }
}

// ------------------------------------------------------------------ equality with native

fn equals_native_when_everything_rejects<M: WamModel>(make: fn(u64) -> M, text: &str) {
    for execution in [Execution::Synchronous, Execution::Concurrent] {
        let p = profile(text, &["mechanisms.tr=false", "or.force=reject", "rr.force=reject"]);
        let cfg = config(execution);
        let r = run(make(5), p, 8, cfg.clone());
        assert_native(&make(5), &r, &cfg);
        // The mechanisms really ran: prefixes started and rejected, gates evaluated and refused.
        let recs = &r.report.records;
        assert!(recs[1..].iter().all(|r| r.path == ReplanPath::RejectedPrefix && r.prefix_started));
        let attempts: usize = recs.iter().map(|r| r.rr_attempts()).sum();
        assert!(attempts > 0 && recs.iter().all(|r| r.rr_accepts() == 0));
    }
}

#[test]
fn joint_equals_native_bit_for_bit_when_everything_rejects() {
    equals_native_when_everything_rejects(Joint::new, JOINT_PROFILE);
}

#[test]
fn two_branch_equals_native_bit_for_bit_when_everything_rejects() {
    equals_native_when_everything_rejects(TwoBranch::new, TWO_PROFILE);
}

#[test]
fn tri_stream_equals_native_bit_for_bit_when_everything_rejects() {
    equals_native_when_everything_rejects(TriStream::new, TRI_PROFILE);
}

fn native_mode_equals_native<M: WamModel>(make: fn(u64) -> M, text: &str) {
    let p = profile(text, &["mode=native"]);
    let cfg = config(Execution::Synchronous);
    let native_evals = native_layer_evals_per_replan(&p, make(5).spec());
    let r = run(make(5), p, 6, cfg.clone());
    assert_native(&make(5), &r, &cfg);
    let m = r.report.mode_report();
    assert_eq!(m.layer_evals_per_replan, native_evals as f64);
    assert_eq!((m.r_rr, m.r_or, m.coverage, m.skip_fraction), (None, None, Some(0.0), Some(0.0)));
}

#[test]
fn native_mode_equals_native_for_all_models() {
    native_mode_equals_native(Joint::new, JOINT_PROFILE);
    native_mode_equals_native(TwoBranch::new, TWO_PROFILE);
    native_mode_equals_native(TriStream::new, TRI_PROFILE);
}

// ------------------------------------------------------------------ layer accounting

fn layer_evals_follow_the_profile<M: WamModel>(make: fn(u64) -> M, text: &str) -> ModeReport {
    let p = profile(text, &[]);
    let spec = make(5).spec().clone();
    let native = native_layer_evals_per_replan(&p, &spec);
    let mut cfg = config(Execution::Concurrent);
    cfg.compare_native = true;
    let r = run(make(5), p.clone(), 24, cfg);
    let recs = &r.report.records;
    let reported: usize = recs.iter().map(|r| r.layer_evals).sum();
    // The prediction from the profile's step table and the observed acceptances …
    let predicted = predicted_layer_evals(&p, &spec, recs).unwrap();
    assert_eq!(reported, predicted, "{}", spec.id);
    // … which is a drop against native.
    let m = r.report.mode_report();
    assert!(m.layer_evals_per_replan < native as f64, "{}: {} vs native {native}", spec.id, m.layer_evals_per_replan);
    // Both gates took both outcomes on these runs.
    let paths: Vec<ReplanPath> = recs.iter().map(|r| r.path).collect();
    assert!(paths.contains(&ReplanPath::AcceptedPrefix) && paths.contains(&ReplanPath::RejectedPrefix), "{paths:?}");
    let (acc, att): (usize, usize) = recs.iter().fold((0, 0), |(a, n), r| (a + r.rr_accepts(), n + r.rr_attempts()));
    assert!(acc > 0 && acc < att, "{}: RR {acc}/{att}", spec.id);
    // Per record: dense − skipped + prefill = evals; skipped = accepts × (e − s).
    for rec in recs {
        for (b, c) in rec.branches.iter().enumerate() {
            let split = p.branch[b].layer_split();
            assert_eq!(c.dense_layers, c.steps * split.num_layers());
            assert_eq!(c.skipped_layers, c.rr_accepts * split.skipped_on_reuse());
        }
    }
    assert!(m.action_rmse_vs_native.is_some_and(|x| x.is_finite()));
    assert!(recs.iter().all(|r| r.action_rmse_vs_native.is_some() && r.o2a_ms.is_some()));
    println!("{}: native {native} layer evals/replan; {}", spec.id, m.to_json());
    m
}

#[test]
fn layer_evaluations_drop_as_the_profile_predicts() {
    layer_evals_follow_the_profile(Joint::new, JOINT_PROFILE);
    layer_evals_follow_the_profile(TwoBranch::new, TWO_PROFILE);
    layer_evals_follow_the_profile(TriStream::new, TRI_PROFILE);
}

/// The accounting identity holds in every ablation mode.
#[test]
fn layer_accounting_identity_in_every_mode() {
    fn check<M: WamModel>(make: fn(u64) -> M, text: &str) {
        for mode in Mode::ABLATION {
            let p = profile(text, &[&format!("mode={}", mode.key())]);
            let spec = make(5).spec().clone();
            let r = run(make(5), p.clone(), 12, config(Execution::Synchronous));
            let recs = &r.report.records;
            let reported: usize = recs.iter().map(|r| r.layer_evals).sum();
            assert_eq!(reported, predicted_layer_evals(&p, &spec, recs).unwrap(), "{} {}", spec.id, mode.key());
            if mode == Mode::Native {
                assert_eq!(reported, recs.len() * native_layer_evals_per_replan(&p, &spec));
            }
        }
    }
    check(Joint::new, JOINT_PROFILE);
    check(TwoBranch::new, TWO_PROFILE);
    check(TriStream::new, TRI_PROFILE);
}

#[test]
fn forced_rates_hit_their_targets_and_keep_the_identity() {
    let p = profile(JOINT_PROFILE, &["or.force=rate:0.838", "rr.force=rate:0.816"]);
    let spec = Joint::new(5).spec().clone();
    let mut reports = Vec::new();
    let mut engine = Engine::new(Joint::new(5), p.clone()).unwrap();
    for episode in 0..6 {
        let mut env = env_for(&spec, 40);
        let cfg = EpisodeConfig { episode, ..config(Execution::Synchronous) };
        let (e, report) = Episode::run(engine, &mut env, cfg).unwrap();
        engine = e;
        let recs = &report.records;
        assert_eq!(recs.iter().map(|r| r.layer_evals).sum::<usize>(), predicted_layer_evals(&p, &spec, recs).unwrap());
        reports.push(report);
    }
    let m = ModeReport::aggregate(&reports);
    let (r_or, r_rr) = (m.r_or.unwrap(), m.r_rr.unwrap());
    assert!((r_or - 0.838).abs() < 0.06, "r_OR {r_or}");
    assert!((r_rr - 0.816).abs() < 0.04, "r_RR {r_rr}");
    // The statistics are still computed for forced verdicts.
    let forced = reports[0].trace.iter().find_map(|e| match &e.kind {
        TraceKind::Decision(Decision::Residual {
            decision: RrDecision::Reuse { streams, verdict: Verdict::Forced },
            ..
        }) => Some(streams[0]),
        _ => None,
    });
    assert!(forced.is_some_and(|g| g.cos.is_finite() && g.fit.is_finite() && (1.0..=1.25).contains(&g.alpha)));
}

// ------------------------------------------------------------------ concurrency

#[test]
fn concurrent_equals_synchronous() {
    fn check<M: WamModel>(make: fn(u64) -> M, text: &str) {
        let p = profile(text, &[]);
        let a = run(make(9), p.clone(), 10, config(Execution::Synchronous));
        let b = run(make(9), p, 10, config(Execution::Concurrent));
        assert_eq!(a.executed, b.executed);
        assert_eq!(a.report.trace, b.report.trace);
        let strip = |r: &EpisodeReport| {
            r.records.iter().map(|x| (x.path, x.layer_evals, x.host_reads, x.branches.clone())).collect::<Vec<_>>()
        };
        assert_eq!(strip(&a.report), strip(&b.report));
        assert!(b.report.records.iter().all(|r| r.o2a_ms.is_some_and(|x| x > 0.0)));
    }
    check(Joint::new, JOINT_PROFILE);
    check(TwoBranch::new, TWO_PROFILE);
    check(TriStream::new, TRI_PROFILE);
}

/// The control thread does not wait for the prefix: `anticipate` returns before it is done.
#[test]
fn anticipate_returns_before_the_prefix_finishes() {
    struct Slow(Joint);
    impl WamModel for Slow {
        type Condition = <Joint as WamModel>::Condition;
        type StepCtx = <Joint as WamModel>::StepCtx;
        fn spec(&self) -> &ModelSpec {
            self.0.spec()
        }
        fn condition(&self, o: &Observation) -> ModelResult<Self::Condition> {
            self.0.condition(o)
        }
        fn solver(&self, b: usize, k: usize, c: &Self::Condition) -> ModelResult<Box<dyn wamachine_solver::Solver>> {
            self.0.solver(b, k, c)
        }
        fn embed(
            &self,
            b: usize,
            i: &StepInput,
            c: &Self::Condition,
        ) -> ModelResult<(wamachine_core::Hidden, Self::StepCtx)> {
            std::thread::sleep(std::time::Duration::from_millis(40));
            self.0.embed(b, i, c)
        }
        fn blocks(
            &self,
            b: usize,
            h: wamachine_core::Hidden,
            l: std::ops::Range<usize>,
            x: &Self::StepCtx,
            c: &Self::Condition,
        ) -> ModelResult<wamachine_core::Hidden> {
            self.0.blocks(b, h, l, x, c)
        }
        fn output(
            &self,
            b: usize,
            h: wamachine_core::Hidden,
            x: &Self::StepCtx,
            i: &StepInput,
            c: &Self::Condition,
        ) -> ModelResult<Vec<candle_core::Tensor>> {
            self.0.output(b, h, x, i, c)
        }
        fn readout(&self, s: &[BranchSample], c: &Self::Condition) -> ModelResult<candle_core::Tensor> {
            self.0.readout(s, c)
        }
    }
    let engine = Engine::new(Slow(Joint::new(1)), profile(JOINT_PROFILE, &[])).unwrap();
    let mut env = env_for(engine.model().spec(), 3);
    let obs = env.reset(0).unwrap();
    let mut ep = Episode::start(engine, config(Execution::Concurrent)).unwrap();
    let actions = ep.act(&obs).unwrap().actions;
    let forecast = env.forecast(&actions);
    let t0 = std::time::Instant::now();
    ep.anticipate(forecast).unwrap();
    assert!(t0.elapsed().as_millis() < 20, "anticipate blocked for {:?}", t0.elapsed());
    let SourceStep::Next(next) = env.execute(&actions).unwrap() else { panic!() };
    ep.act(&next).unwrap();
    let (_, report) = ep.finish().unwrap();
    // The prefix (1 step, ≥ 40 ms) ran while the control thread was free; the second replan's
    // O2A includes waiting for whatever was left of it.
    assert!(report.records[1].prefix_started);
}

/// The anticipatory prefix never emits actions: one readout per replan, whatever the paths.
#[test]
fn the_prefix_never_reads_out_actions() {
    struct Counting(TwoBranch, std::sync::Arc<std::sync::atomic::AtomicUsize>);
    impl WamModel for Counting {
        type Condition = <TwoBranch as WamModel>::Condition;
        type StepCtx = <TwoBranch as WamModel>::StepCtx;
        fn spec(&self) -> &ModelSpec {
            self.0.spec()
        }
        fn condition(&self, o: &Observation) -> ModelResult<Self::Condition> {
            self.0.condition(o)
        }
        fn solver(&self, b: usize, k: usize, c: &Self::Condition) -> ModelResult<Box<dyn wamachine_solver::Solver>> {
            self.0.solver(b, k, c)
        }
        fn prepare_branch(&self, b: usize, c: &mut Self::Condition, e: &[BranchSample]) -> ModelResult<()> {
            self.0.prepare_branch(b, c, e)
        }
        fn embed(
            &self,
            b: usize,
            i: &StepInput,
            c: &Self::Condition,
        ) -> ModelResult<(wamachine_core::Hidden, Self::StepCtx)> {
            self.0.embed(b, i, c)
        }
        fn blocks(
            &self,
            b: usize,
            h: wamachine_core::Hidden,
            l: std::ops::Range<usize>,
            x: &Self::StepCtx,
            c: &Self::Condition,
        ) -> ModelResult<wamachine_core::Hidden> {
            self.0.blocks(b, h, l, x, c)
        }
        fn output(
            &self,
            b: usize,
            h: wamachine_core::Hidden,
            x: &Self::StepCtx,
            i: &StepInput,
            c: &Self::Condition,
        ) -> ModelResult<Vec<candle_core::Tensor>> {
            self.0.output(b, h, x, i, c)
        }
        fn readout(&self, s: &[BranchSample], c: &Self::Condition) -> ModelResult<candle_core::Tensor> {
            self.1.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            self.0.readout(s, c)
        }
    }
    let calls = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let model = Counting(TwoBranch::new(3), calls.clone());
    let r = run(model, profile(TWO_PROFILE, &[]), 12, config(Execution::Concurrent));
    let paths: Vec<ReplanPath> = r.report.records.iter().map(|r| r.path).collect();
    assert!(paths.contains(&ReplanPath::AcceptedPrefix) && paths.contains(&ReplanPath::RejectedPrefix));
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), r.report.records.len());
}

// ------------------------------------------------------------------ rebinding

/// A rejected prefix leaves no trace: its replan equals a refresh with OR off.
#[test]
fn rejected_prefix_has_no_side_effects() {
    fn check<M: WamModel>(make: fn(u64) -> M, text: &str) {
        let a = run(make(4), profile(text, &["or.force=reject"]), 10, config(Execution::Synchronous));
        let b = run(make(4), profile(text, &["mechanisms.or=false"]), 10, config(Execution::Synchronous));
        assert_eq!(a.executed, b.executed);
        assert!(a.report.records[1..].iter().all(|r| r.path == ReplanPath::RejectedPrefix));
        assert!(b.report.records[1..].iter().all(|r| r.path == ReplanPath::Refresh));
    }
    check(Joint::new, JOINT_PROFILE);
    check(TwoBranch::new, TWO_PROFILE);
    check(TriStream::new, TRI_PROFILE);
}

/// With an exact forecast the predicted condition is the real one, so an accepted prefix
/// continued from its retained latent + solver history (RES x0 history included) must equal
/// the refresh path from the same TR init bit for bit.
#[test]
fn accepted_prefix_with_exact_forecast_equals_refresh() {
    fn check<M: WamModel>(make: fn(u64) -> M, text: &str, rr: &str) {
        let exact = |model: M, p: Profile| {
            let engine = Engine::new(model, p).unwrap();
            let mut env = env_for(engine.model().spec(), 10);
            env.source = SyntheticEnv::new(SyntheticConfig {
                forecast_error: 0.0,
                bad_forecast_prob: 0.0,
                horizon: 10,
                ..env.source.config().clone()
            });
            let (_, report) = Episode::run(engine, &mut env, config(Execution::Synchronous)).unwrap();
            (report, env.executed)
        };
        let (ra, a) = exact(make(6), profile(text, &["or.kappa_max=100", rr]));
        let (rb, b) = exact(make(6), profile(text, &["mechanisms.or=false", rr]));
        assert!(ra.records[1..].iter().all(|r| r.path == ReplanPath::AcceptedPrefix && r.or_score == Some(0.0)));
        assert!(rb.records[1..].iter().all(|r| r.path == ReplanPath::Refresh));
        assert_eq!(a, b);
    }
    // Natural RR gates: the layer state carried across the rebinding decides the same way.
    check(Joint::new, JOINT_PROFILE, "rr.force=natural");
    check(TwoBranch::new, TWO_PROFILE, "rr.force=natural");
    // The tri-stream profile runs RR only on the prefix path, so the paths differ unless RR
    // computes every middle.
    check(TriStream::new, TRI_PROFILE, "rr.force=reject");
}

#[test]
fn kappa_limit_forces_a_refresh_in_the_engine() {
    let r = run(Joint::new(2), profile(JOINT_PROFILE, &["or.force=accept"]), 10, config(Execution::Synchronous));
    let paths: Vec<ReplanPath> = r.report.records.iter().map(|r| r.path).collect();
    use ReplanPath::*;
    assert_eq!(
        paths,
        vec![
            First,
            AcceptedPrefix,
            AcceptedPrefix,
            AcceptedPrefix,
            ForcedRefresh,
            AcceptedPrefix,
            AcceptedPrefix,
            AcceptedPrefix,
            ForcedRefresh,
            AcceptedPrefix
        ]
    );
    let kappas: Vec<u32> = r.report.records.iter().map(|r| r.kappa).collect();
    assert_eq!(kappas, vec![0, 1, 2, 3, 0, 1, 2, 3, 0, 1]);
    // The forced refresh skipped its prefix.
    assert!(!r.report.records[4].prefix_started);
    let skips = r
        .report
        .trace
        .iter()
        .filter(|e| matches!(e.kind, TraceKind::Decision(Decision::Prefix(PrefixPlan::SkipKappaLimit { kappa: 3 }))))
        .count();
    assert_eq!(skips, 2);
    let phases: Vec<Phase> = r
        .report
        .trace
        .iter()
        .filter(|e| e.replan == 4)
        .filter_map(|e| if let TraceKind::Phase(p) = e.kind { Some(p) } else { None })
        .collect();
    assert_eq!(phases, vec![Phase::AwaitingObservation, Phase::Refreshing(RefreshReason::KappaLimit)]);
    let m = r.report.mode_report();
    assert_eq!(m.r_or, Some(1.0));
    assert_eq!(m.coverage, Some(7.0 / 9.0));
}

// ------------------------------------------------------------------ accounting

/// Host reads inside the loop are exactly: one flag read per DiT step, one per RR gate, one per
/// TR init, the OR score, the rebinding check, and the action result.
#[test]
fn host_reads_are_counted_exactly() {
    fn check<M: WamModel>(make: fn(u64) -> M, text: &str) {
        let r = run(make(3), profile(text, &[]), 16, config(Execution::Synchronous));
        let n = r.report.records.len();
        for (i, rec) in r.report.records.iter().enumerate() {
            let steps: usize = rec.branches.iter().map(|b| b.steps).sum();
            let inits = match rec.path {
                ReplanPath::First => 0,
                // One TR init, whether computed by the prefix (and reused) or by the refresh.
                _ => 1,
            };
            let score = usize::from(rec.or_score.is_some());
            let rebind = usize::from(rec.path == ReplanPath::AcceptedPrefix);
            // The last record also holds the unconsumed prefix of replan n (its TR init read).
            let unconsumed = r.report.trace.iter().any(|e| {
                e.replan == n && matches!(e.kind, TraceKind::Decision(Decision::PrefixEnded(PrefixOutcome::Retained)))
            });
            let tail = usize::from(i == n - 1 && unconsumed);
            let want = steps + rec.rr_attempts() + inits + score + rebind + 1 + tail;
            assert_eq!(rec.host_reads, want, "replan {i} ({:?})", rec.path);
        }
    }
    check(Joint::new, JOINT_PROFILE);
    check(TwoBranch::new, TWO_PROFILE);
    check(TriStream::new, TRI_PROFILE);
}

/// GPU time per replan = the DiT spans: two per RR step (head+probe, then the rest), one per
/// plain step, one per prepare; prefixes are counted in the replan they anticipate.
#[test]
fn dit_time_counts_foreground_and_prefix_spans() {
    let p = profile(TWO_PROFILE, &[]);
    let engine = Engine::new(TwoBranch::new(1), p).unwrap().with_clock(Box::new(SpanClock::new(1.0)));
    let mut env = env_for(engine.model().spec(), 12);
    let (_, report) = Episode::run(engine, &mut env, config(Execution::Concurrent)).unwrap();
    for rec in &report.records {
        let spans: usize = rec.branches.iter().map(|b| 2 * b.steps + b.prepare_calls).sum();
        assert_eq!(rec.gpu_ms, spans as f64, "replan {}", rec.replan);
        let anticipatory: usize = rec.branches.iter().map(|b| 2 * b.anticipatory_steps).sum();
        let prefixes = usize::from(rec.prefix_started) + usize::from(rec.unconsumed_prefix);
        assert_eq!(rec.gpu_ms_anticipatory, (anticipatory + prefixes) as f64);
        assert_eq!(rec.gpu_ms, rec.gpu_ms_foreground + rec.gpu_ms_anticipatory);
        // By branch and kind: two spans per step, one per prepare call, in the branch's own
        // entries; the split sums to the replan's GPU ms (the unconsumed prefix included).
        let step: Vec<f64> = rec.branches.iter().map(|b| (2 * b.steps) as f64).collect();
        let prepare: Vec<f64> = rec.branches.iter().map(|b| b.prepare_calls as f64).collect();
        assert_eq!(rec.gpu_ms_step_by_branch, step, "replan {}", rec.replan);
        assert_eq!(rec.gpu_ms_prepare_by_branch, prepare, "replan {}", rec.replan);
        let split: f64 = rec.gpu_ms_step_by_branch.iter().chain(&rec.gpu_ms_prepare_by_branch).sum();
        assert_eq!(split, rec.gpu_ms, "replan {}", rec.replan);
    }
    assert!(report.records.last().unwrap().unconsumed_prefix, "the last record holds a prefix");
    let m = report.mode_report();
    let total: f64 = report.records.iter().map(|r| r.gpu_ms).sum();
    assert_eq!(m.gpu_ms_per_replan, total / report.records.len() as f64);
    let d = ModeDetails::aggregate(std::slice::from_ref(&report));
    let n = report.records.len() as f64;
    let steps = |b: usize| report.records.iter().map(|r| 2 * r.branches[b].steps).sum::<usize>() as f64 / n;
    assert_eq!(d.branch_step_ms_per_replan, vec![steps(0), steps(1)]);
    let split: f64 = d.branch_step_ms_per_replan.iter().chain(&d.branch_prepare_ms_per_replan).sum();
    assert!((split - m.gpu_ms_per_replan).abs() < 1e-9 * m.gpu_ms_per_replan, "{split} vs {}", m.gpu_ms_per_replan);
}

/// With the wall clock (the CPU default) the per-branch split also accounts for all of the
/// replan's DiT time, and a branch without a prefill has only its (empty) prepare calls.
#[test]
fn wall_clock_split_sums_to_the_replan() {
    for execution in [Execution::Synchronous, Execution::Concurrent] {
        let r = run(TwoBranch::new(2), profile(TWO_PROFILE, &[]), 10, config(execution));
        for rec in &r.report.records {
            assert_eq!((rec.gpu_ms_step_by_branch.len(), rec.gpu_ms_prepare_by_branch.len()), (2, 2));
            let split: f64 = rec.gpu_ms_step_by_branch.iter().chain(&rec.gpu_ms_prepare_by_branch).sum();
            assert!(rec.gpu_ms > 0.0 && (split - rec.gpu_ms).abs() <= 1e-9 * rec.gpu_ms, "{rec:?}");
            assert!(rec.gpu_ms_step_by_branch.iter().all(|&ms| ms > 0.0), "{rec:?}");
        }
    }
}

/// The host stages of a replan are timed into its record: the real observation's `condition`
/// and the readout, and for the prefix that fed it the model's ψ and the predicted
/// observation's `condition`; none of it is DiT time.
#[test]
fn host_stages_are_timed_outside_the_dit_time() {
    const PAUSE: std::time::Duration = std::time::Duration::from_millis(3);
    struct Paused(Joint);
    impl WamModel for Paused {
        type Condition = <Joint as WamModel>::Condition;
        type StepCtx = <Joint as WamModel>::StepCtx;
        fn spec(&self) -> &ModelSpec {
            self.0.spec()
        }
        fn condition(&self, o: &Observation) -> ModelResult<Self::Condition> {
            std::thread::sleep(PAUSE);
            self.0.condition(o)
        }
        fn solver(&self, b: usize, k: usize, c: &Self::Condition) -> ModelResult<Box<dyn wamachine_solver::Solver>> {
            self.0.solver(b, k, c)
        }
        fn embed(
            &self,
            b: usize,
            i: &StepInput,
            c: &Self::Condition,
        ) -> ModelResult<(wamachine_core::Hidden, Self::StepCtx)> {
            self.0.embed(b, i, c)
        }
        fn blocks(
            &self,
            b: usize,
            h: wamachine_core::Hidden,
            l: std::ops::Range<usize>,
            x: &Self::StepCtx,
            c: &Self::Condition,
        ) -> ModelResult<wamachine_core::Hidden> {
            self.0.blocks(b, h, l, x, c)
        }
        fn output(
            &self,
            b: usize,
            h: wamachine_core::Hidden,
            x: &Self::StepCtx,
            i: &StepInput,
            c: &Self::Condition,
        ) -> ModelResult<Vec<candle_core::Tensor>> {
            self.0.output(b, h, x, i, c)
        }
        fn readout(&self, s: &[BranchSample], c: &Self::Condition) -> ModelResult<candle_core::Tensor> {
            std::thread::sleep(PAUSE);
            self.0.readout(s, c)
        }
        fn forecast(
            &self,
            _: &[BranchSample],
            _: &Self::Condition,
            current: &Observation,
        ) -> ModelResult<Option<Observation>> {
            std::thread::sleep(PAUSE);
            Ok(Some(current.clone()))
        }
    }
    let ms = PAUSE.as_secs_f64() * 1e3;
    for execution in [Execution::Synchronous, Execution::Concurrent] {
        let engine = Engine::new(Paused(Joint::new(2)), profile(JOINT_PROFILE, &[]))
            .unwrap()
            .with_clock(Box::new(SpanClock::new(1.0)));
        // 7 replans: the last one (κ = 2) still starts a prefix, which no replan consumes.
        let mut env = env_for(engine.model().spec(), 7);
        let cfg = EpisodeConfig { forecast: Forecast::Model, ..config(execution) };
        let (_, report) = Episode::run(engine, &mut env, cfg).unwrap();
        let recs = &report.records;
        assert!(recs.iter().any(|r| r.prefix_started) && recs.last().unwrap().unconsumed_prefix);
        for rec in recs {
            assert!(rec.encode_ms >= ms && rec.readout_ms >= ms, "{rec:?}");
            // The prefix's stages belong to the replan it fed (the last record: also the
            // unconsumed prefix).
            let prefixes = usize::from(rec.prefix_started) + usize::from(rec.unconsumed_prefix);
            for stage in [rec.anticipatory_forecast_ms, rec.anticipatory_encode_ms] {
                assert!(stage >= prefixes as f64 * ms && (prefixes > 0 || stage == 0.0), "{rec:?}");
            }
            let spans: usize = rec.branches.iter().map(|b| 2 * b.steps + b.prepare_calls).sum();
            assert_eq!(rec.gpu_ms, spans as f64, "replan {}", rec.replan);
        }
    }
    // A forecast from the caller spends no ψ time.
    let engine = Engine::new(Paused(Joint::new(2)), profile(JOINT_PROFILE, &[])).unwrap();
    let mut env = env_for(engine.model().spec(), 6);
    let (_, report) = Episode::run(engine, &mut env, config(Execution::Synchronous)).unwrap();
    assert!(report.records.iter().all(|r| r.anticipatory_forecast_ms == 0.0));
    assert!(report.records.iter().any(|r| r.anticipatory_encode_ms >= ms));
}

// ------------------------------------------------------------------ NaN safety

/// Runs the Joint model (RR forced to reject so a fresh-noise fallback equals native exactly)
/// with one fault; returns the run.
fn with_fault<M: WamModel>(make: fn(u64) -> M, text: &str, fault: Fault, or_force: &str) -> Run {
    let p = profile(text, &["rr.force=reject", or_force]);
    let mut engine = Engine::new(make(8), p).unwrap();
    engine.inject(fault);
    let mut env = env_for(engine.model().spec(), 6);
    let (_, report) = Episode::run(engine, &mut env, config(Execution::Concurrent)).unwrap();
    Run { report, seen: env.observations, executed: env.executed }
}

fn assert_fallback<M: WamModel>(make: fn(u64) -> M, r: &Run, replan: usize, source: NonFiniteSource) {
    let events: Vec<&NonFiniteEvent> = r.report.records.iter().flat_map(|r| &r.non_finite).collect();
    assert_eq!(events.len(), 1, "{events:?}");
    assert_eq!((events[0].source, events[0].replan), (source, replan));
    assert_eq!(r.report.records[replan].path, ReplanPath::Fallback);
    assert!(r.executed.iter().flatten().all(|v| v.is_finite()));
    // The fallback is a fresh-noise native replan.
    let cfg = config(Execution::Concurrent);
    let want = native_actions(&make(8), &r.seen[replan], cfg.seed, cfg.episode, replan);
    assert_eq!(r.executed[replan], want);
    // Logged in the trace with its source, and the episode went on normally.
    assert!(r
        .report
        .trace
        .iter()
        .any(|e| matches!(&e.kind, TraceKind::Decision(Decision::NonFinite(ev)) if ev.source == source)));
    assert!(r.report.records[replan + 1..].iter().all(|r| r.path != ReplanPath::Fallback && r.non_finite.is_empty()));
    assert_eq!(ModeDetails::aggregate(std::slice::from_ref(&r.report)).non_finite_events.values().sum::<usize>(), 1);
}

#[test]
fn nan_in_model_output_foreground() {
    let f = Fault {
        replan: 2,
        target: FaultTarget::ModelOutput { branch: 0, track: 0, stage: 3, during: During::Foreground },
    };
    let r = with_fault(Joint::new, JOINT_PROFILE, f, "or.force=accept");
    assert_fallback(Joint::new, &r, 2, NonFiniteSource::ModelOutput);
    // Second track of the tri-stream model, in the prefix: the next replan falls back.
    let f =
        Fault { replan: 3, target: FaultTarget::ModelOutput { branch: 0, track: 1, stage: 4, during: During::Prefix } };
    let r = with_fault(TriStream::new, TRI_PROFILE, f, "or.force=accept");
    assert_fallback(TriStream::new, &r, 3, NonFiniteSource::ModelOutput);
    assert!(r.report.records[3].non_finite[0].anticipatory);
}

#[test]
fn nan_produced_by_the_model_itself() {
    fn make(seed: u64) -> TwoBranch {
        let mut m = TwoBranch::new(seed);
        // Call 0..=19 are replan 0 (10 video + 10 action), the 25th call is in replan 1 or its prefix.
        m.nan = NanAt::at(25);
        m
    }
    let p = profile(TWO_PROFILE, &["rr.force=reject", "or.force=reject"]);
    let engine = Engine::new(make(8), p).unwrap();
    let mut env = env_for(engine.model().spec(), 5);
    let (_, report) = Episode::run(engine, &mut env, config(Execution::Synchronous)).unwrap();
    let events: Vec<&NonFiniteEvent> = report.records.iter().flat_map(|r| &r.non_finite).collect();
    assert_eq!(events.len(), 1);
    assert_eq!(events[0].source, NonFiniteSource::ModelOutput);
    assert!(env.executed.iter().flatten().all(|v| v.is_finite()));
    assert_eq!(report.records[events[0].replan].path, ReplanPath::Fallback);
}

#[test]
fn nan_in_retained_endpoint_and_direction() {
    for (target, source) in [
        (FaultTarget::Endpoint { branch: 0, track: 0 }, NonFiniteSource::Endpoint),
        (FaultTarget::Direction { branch: 0, track: 0 }, NonFiniteSource::Direction),
    ] {
        // Retained after replan 1, detected by the TR init of replan 2's prefix.
        let r = with_fault(Joint::new, JOINT_PROFILE, Fault { replan: 1, target }, "or.force=accept");
        assert_fallback(Joint::new, &r, 2, source);
        // With OR off the refresh's own init detects it.
        let r = with_fault(Joint::new, JOINT_PROFILE, Fault { replan: 1, target }, "mechanisms.or=false");
        assert_fallback(Joint::new, &r, 2, source);
    }
    // The action branch of the two-branch model (shifted track).
    let f = Fault { replan: 2, target: FaultTarget::Endpoint { branch: 1, track: 0 } };
    let r = with_fault(TwoBranch::new, TWO_PROFILE, f, "or.force=reject");
    assert_fallback(TwoBranch::new, &r, 3, NonFiniteSource::Endpoint);
}

#[test]
fn nan_in_retained_residuals() {
    for (target, source) in [
        (FaultTarget::MiddleResidual { branch: 0, during: During::Foreground }, NonFiniteSource::MiddleResidual),
        (FaultTarget::ProbeResidual { branch: 0, during: During::Foreground }, NonFiniteSource::ProbeResidual),
    ] {
        let r = with_fault(Joint::new, JOINT_PROFILE, Fault { replan: 0, target }, "or.force=accept");
        assert_fallback(Joint::new, &r, 0, source);
    }
    // Stored during the prefix of replan 2 (tri-stream: RR only on the prefix path).
    // (κ_max = 1: replan 1 accepts, 2 is a forced refresh without prefix, 3 has one.)
    let f = Fault { replan: 3, target: FaultTarget::MiddleResidual { branch: 0, during: During::Prefix } };
    let r = with_fault(TriStream::new, TRI_PROFILE, f, "or.force=accept");
    assert_fallback(TriStream::new, &r, 3, NonFiniteSource::MiddleResidual);
    assert!(r.report.records[3].non_finite[0].anticipatory);
    // Action branch of the two-branch model.
    let f = Fault { replan: 1, target: FaultTarget::ProbeResidual { branch: 1, during: During::Foreground } };
    let r = with_fault(TwoBranch::new, TWO_PROFILE, f, "or.force=accept");
    assert_fallback(TwoBranch::new, &r, 1, NonFiniteSource::ProbeResidual);
}

#[test]
fn nan_in_retained_solver_history() {
    // RES history x0 of the Cosmos-like prefix, detected at rebinding.
    let f = Fault { replan: 2, target: FaultTarget::SolverHistory { branch: 0, track: 0 } };
    let r = with_fault(Joint::new, JOINT_PROFILE, f, "or.force=accept");
    assert_fallback(Joint::new, &r, 2, NonFiniteSource::SolverHistory);
    // Flow Euler keeps no history: the retained latent of the video prefix.
    let f = Fault { replan: 1, target: FaultTarget::SolverHistory { branch: 0, track: 0 } };
    let r = with_fault(TwoBranch::new, TWO_PROFILE, f, "or.force=accept");
    assert_fallback(TwoBranch::new, &r, 1, NonFiniteSource::SolverHistory);
    // A rejected prefix is never reused, so its corrupt state is harmless.
    let f = Fault { replan: 1, target: FaultTarget::SolverHistory { branch: 0, track: 0 } };
    let r = with_fault(Joint::new, JOINT_PROFILE, f, "or.force=reject");
    assert!(r.report.records.iter().all(|r| r.non_finite.is_empty()));
}

#[test]
fn nan_in_action_readout() {
    let r = with_fault(Joint::new, JOINT_PROFILE, Fault { replan: 3, target: FaultTarget::Action }, "or.force=reject");
    assert_fallback(Joint::new, &r, 3, NonFiniteSource::Action);
}

#[test]
fn persistent_nan_returns_no_action() {
    // Two faults in the same replan: the fallback fails too.
    let p = profile(JOINT_PROFILE, &["rr.force=reject"]);
    let mut engine = Engine::new(Joint::new(8), p).unwrap();
    engine.inject(Fault { replan: 0, target: FaultTarget::Action });
    engine.inject(Fault { replan: 0, target: FaultTarget::Action });
    let mut env = env_for(engine.model().spec(), 4);
    let obs = env.reset(0).unwrap();
    let mut ep = Episode::start(engine, config(Execution::Synchronous)).unwrap();
    match ep.act(&obs) {
        Err(EngineError::Unrecoverable { replan: 0, event }) => assert_eq!(event.source, NonFiniteSource::Action),
        other => panic!("expected Unrecoverable, got {other:?}"),
    }
}

// ------------------------------------------------------------------ binding

#[test]
fn profile_must_fit_the_model() {
    let e = Engine::new(Joint::new(1), profile(JOINT_PROFILE, &["branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }"]))
        .err()
        .unwrap();
    assert_eq!(e.to_string(), "profile.branch[joint].split: L = 4 but the model has 8 layers");
    let e = Engine::new(Joint::new(1), profile(JOINT_PROFILE, &["branch.joint.track.joint.scope=2..9"])).err().unwrap();
    assert_eq!(
        e.to_string(),
        "profile.branch[joint].track[joint].scope: scope 2..9 is empty or outside the track's 6 slots"
    );
    let e = Engine::new(TwoBranch::new(1), profile(JOINT_PROFILE, &[])).err().unwrap();
    assert!(e.to_string().contains("profile branches [joint] vs model branches [video, action]"), "{e}");
}
