//! Image + state + instruction → actions for all three models at tiny size on CPU: shapes,
//! finiteness, determinism, native and stateful engines, the text embedding computed once per
//! instruction, the O2A breakdown, and stateful = native bit for bit when every mechanism
//! rejects (CONVENTIONS "Noise").

mod common;

use wamachine_policy::build::{self, BuildOptions, Size};
use wamachine_policy::{Adapter, Policy, PolicyOutput, RawObservation, WamPolicy};
use wamachine_stateful::{Mode, ReplanPath};

const SEED: u64 = 17;
const REPLANS: usize = 3;
const TASK: &str = "pick up the black bowl and place it on the plate";

/// Everything off except the prefix, which always runs and is always rejected: the CONVENTIONS
/// case in which the stateful run must equal native bit for bit.
const REJECT_ALL: [&str; 3] = ["mechanisms.tr=false", "or.force=reject", "rr.force=reject"];
/// The accepted-prefix path on every replan (random weights never pass the natural OR gate).
const ACCEPT: [&str; 2] = ["or.force=accept", "or.kappa_max=100"];

fn episode(policy: &mut dyn Policy, obs: impl Fn(usize) -> RawObservation, anticipate: bool) -> Vec<PolicyOutput> {
    policy.reset(TASK).unwrap();
    let chunks: Vec<PolicyOutput> = (0..REPLANS)
        .map(|t| {
            let chunk = policy.act(&obs(t)).unwrap();
            if anticipate && t + 1 < REPLANS {
                policy.anticipate(None).unwrap();
            }
            chunk
        })
        .collect();
    if anticipate && policy.profile().mechanisms.or {
        for c in &chunks[1..] {
            let r = &c.record;
            assert!(r.anticipatory_forecast_ms > 0.0, "the prefix decodes the predicted frames: {r:?}");
            assert!(r.anticipatory_encode_ms > 0.0, "and encodes the predicted observation: {r:?}");
        }
    }
    chunks
}

fn check_chunks(chunks: &[PolicyOutput], shape: [usize; 2]) {
    for (t, c) in chunks.iter().enumerate() {
        let a = &c.actions;
        assert_eq!(a.replan, t);
        assert_eq!(a.shape, shape);
        assert_eq!(a.values.len(), shape[0] * shape[1]);
        assert!(a.values.iter().all(|v| v.is_finite()), "replan {t}: non-finite action");
        let o = &c.timing;
        assert!(o.encode_ms > 0.0 && o.dit_ms > 0.0 && o.decode_ms > 0.0 && o.preprocess_ms > 0.0, "{o:?}");
        let parts = o.preprocess_ms + o.encode_ms + o.dit_ms + o.decode_ms;
        assert!(parts <= o.o2a_ms + 1e-6, "stages {parts} ms exceed O2A {} ms", o.o2a_ms);
        assert_eq!(c.record.o2a_ms, Some(o.o2a_ms));
    }
    // the observations change, so do the chunks
    assert_ne!(chunks[0].actions.values, chunks[1].actions.values);
}

/// Mean O2A breakdown over the replans after the first (printed with `--nocapture`).
fn report(model: &str, mode: &str, chunks: &[PolicyOutput]) {
    let later = &chunks[1..];
    let mean = |f: fn(&PolicyOutput) -> f64| later.iter().map(f).sum::<f64>() / later.len() as f64;
    println!(
        "{model} {mode}: O2A {:.1} ms = preprocess {:.1} + encode {:.1} + DiT {:.1} + decode {:.2} + other {:.1}; \
         layer evals {:.0}/replan",
        mean(|c| c.timing.o2a_ms),
        mean(|c| c.timing.preprocess_ms),
        mean(|c| c.timing.encode_ms),
        mean(|c| c.timing.dit_ms),
        mean(|c| c.timing.decode_ms),
        mean(|c| c.timing.other_ms),
        mean(|c| c.record.layer_evals as f64),
    );
}

fn values(chunks: &[PolicyOutput]) -> Vec<Vec<f32>> {
    chunks.iter().map(|c| c.actions.values.clone()).collect()
}

/// The small-size policy of a builder in `mode`.
fn small<A: Adapter>(
    build: fn(&BuildOptions) -> wamachine_policy::Result<build::Built<WamPolicy<A>>>,
    mode: Mode,
) -> WamPolicy<A> {
    build(&BuildOptions::cpu(Size::Small, SEED)).unwrap().policy.with_mode(mode).unwrap()
}

/// The shared checks of one model.
fn model<A: Adapter>(
    id: &str,
    build: impl Fn(Mode) -> WamPolicy<A>,
    obs: impl Fn(usize) -> RawObservation + Copy,
    shape: [usize; 2],
) {
    // native: every replan from fresh noise, no prefix
    let mut native = build(Mode::Native);
    let n = episode(&mut native, obs, true);
    check_chunks(&n, shape);
    report(id, "native", &n);
    assert!(n.iter().all(|c| !c.record.prefix_started));
    assert_eq!(native.text_encodes(), 1);

    // stateful, accepted prefix on every later replan (TR init, OR continue, RR gates)
    let mut accept = build(Mode::Stateful);
    accept = accept.with_overrides(&ACCEPT).unwrap();
    let a = episode(&mut accept, obs, true);
    check_chunks(&a, shape);
    report(id, "stateful (prefix accepted)", &a);
    assert_eq!(a[0].record.path, ReplanPath::First);
    assert!(a[1..].iter().all(|c| c.record.path == ReplanPath::AcceptedPrefix), "{:?}", a[1].record.path);
    assert!(a[1..].iter().all(|c| c.record.layer_evals < n[1].record.layer_evals));
    // the OR score compared the real observation with the decoded prediction
    assert!(a[1..].iter().all(|c| c.record.or_score.is_some_and(|s| s.is_finite() && s > 0.0)));
    assert_ne!(a[1].actions.values, n[1].actions.values);

    // stateful with the profile's natural gates: the prefix is scored on the decoded prediction
    let mut natural = build(Mode::Stateful);
    let s = episode(&mut natural, obs, true);
    check_chunks(&s, shape);
    assert!(s[1..].iter().all(|c| {
        matches!(c.record.path, ReplanPath::AcceptedPrefix | ReplanPath::RejectedPrefix)
            && c.record.or_score.is_some_and(f64::is_finite)
    }));

    // stateful with every mechanism rejecting: a fresh policy, the prefix (decode of the
    // predicted frames, encode, anticipatory steps) runs and is thrown away → native bit for bit
    let mut reject = build(Mode::Stateful).with_overrides(&REJECT_ALL).unwrap();
    let r = episode(&mut reject, obs, true);
    assert!(r[1..].iter().all(|c| c.record.path == ReplanPath::RejectedPrefix && c.record.prefix_started));
    assert_eq!(values(&r), values(&n), "deterministic: independent builds, same seed, same actions");

    // the text embedding: once per distinct instruction, across episodes
    native.reset(TASK).unwrap();
    native.reset("stack the cups").unwrap();
    native.reset(TASK).unwrap();
    assert_eq!(native.text_encodes(), 2);
    // a new episode of the same instruction draws the next episode's noise
    let again = native.act(&obs(0)).unwrap();
    assert!(again.actions.values.iter().all(|v| v.is_finite()));
    assert_ne!(again.actions.values, n[0].actions.values);
}

#[test]
fn cosmos_end_to_end() {
    model("cosmos", |m| small(build::cosmos, m), common::cosmos_obs, [16, 7]);
}

#[test]
fn fastwam_end_to_end() {
    model("fastwam", |m| small(build::fastwam, m), common::fastwam_obs, [8, 7]);
    // executable actions: the gripper is binarized to −1 / +1 (0 only for an exact 0)
    let mut p = small(build::fastwam, Mode::Native);
    p.reset(TASK).unwrap();
    let c = p.act(&common::fastwam_obs(0)).unwrap().actions;
    assert!((0..8).all(|i| [-1.0, 0.0, 1.0].contains(&c.row(i)[6])), "{:?}", c.values);
}

#[test]
fn motus_end_to_end() {
    model("motus", |m| small(build::motus, m), common::motus_obs, [16, 14]);
}

/// The prefix on a worker thread while the actions "execute": the same computations in the same
/// order, so the same actions; the next `act` joins it.
#[test]
fn concurrent_prefix_gives_the_same_actions() {
    use wamachine_policy::Execution;
    let build =
        |execution| small(build::fastwam, Mode::Stateful).with_overrides(&ACCEPT).unwrap().with_execution(execution);
    let mut sync = build(Execution::Synchronous);
    let s = episode(&mut sync, common::fastwam_obs, true);
    let mut conc = build(Execution::Concurrent);
    conc.reset(TASK).unwrap();
    let mut c = Vec::new();
    for t in 0..REPLANS {
        let chunk = conc.act(&common::fastwam_obs(t)).unwrap();
        if t > 0 {
            assert!(chunk.record.anticipatory_forecast_ms > 0.0, "{:?}", chunk.record);
            assert_eq!(chunk.record.path, ReplanPath::AcceptedPrefix);
        }
        c.push(chunk);
        // returns at once; the engine is on the worker until the episode ends
        conc.anticipate(None).unwrap();
        assert!(conc.engine().is_none());
    }
    assert_eq!(values(&c), values(&s));
    let report = conc.finish(None).unwrap().unwrap();
    assert_eq!(report.records.len(), REPLANS);
    assert!(report.records.last().unwrap().unconsumed_prefix, "the last prefix was never used");
    assert!(conc.engine().is_some());
}
