//! CPU regression benches (criterion) on the embedded tiny models (`wamachine::policy::build`,
//! seeded random weights, f32), their adapters driven directly: per model
//! - `dit_forward/<id>`: one full DiT call of the first branch (embed, all blocks, output head),
//! - `rr_skipped_step/<id>`: one Residual-Rescaling step that reuses the middle: head + probe,
//!   the gate read and α, `h_e = h_s + α·R_a`, tail, output head,
//! - `solver_step/<id>`: one solver update of the first track (RES 2ab / flow Euler),
//! - `or_score/<id>`: the Observation Rebinding consistency score S of a predicted observation.
//!
//! `cargo bench -p wamachine --bench cpu` (`-- dit_forward` to filter).

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use wamachine::core::Hidden;
use wamachine::policy::build::{self, BuildOptions, Size};
use wamachine::policy::synthetic::INSTRUCTION;
use wamachine::policy::Policy;
use wamachine::solver::{Solver, SolverState};
use wamachine::stateful::observation_rebind::consistency;
use wamachine::stateful::residual_rescale::{gate_read, reuse, LayerState, RrGate};
use wamachine::stateful::{
    Observation, ObservationSource, Profile, StepInput, SyntheticConfig, SyntheticEnv, TrackInput, WamModel,
};

fn step_input(solvers: &[Box<dyn Solver>], states: &[SolverState]) -> StepInput {
    let stage = states[0].stage();
    let tracks = solvers
        .iter()
        .zip(states)
        .map(|(s, st)| TrackInput {
            latent: s.model_input(st).unwrap(),
            sigma: s.schedule().sigma(stage).unwrap(),
            time: s.schedule().time_input(stage).unwrap(),
        })
        .collect();
    StepInput { stage, tracks }
}

fn bench_model<M: WamModel>(c: &mut Criterion, id: &str, policy: M, profile: &Profile) {
    let spec = policy.spec().clone();
    let branch = &spec.branches[0];
    let split = profile.branch[0].layer_split();
    let (l, q, s, e) = (branch.num_layers, split.q(), split.s(), split.e());
    let mut env = SyntheticEnv::new(SyntheticConfig::for_model(&spec));
    let obs = env.reset(0).unwrap();
    let cond = policy.condition(&obs).unwrap();
    let solvers: Vec<Box<dyn Solver>> = (0..branch.tracks.len()).map(|k| policy.solver(0, k, &cond).unwrap()).collect();
    let mut noise = wamachine::solver::SeededNoise::new(11);
    let states: Vec<SolverState> = solvers
        .iter()
        .enumerate()
        .map(|(k, sv)| {
            let eps = noise.standard_normal(branch.tracks[k].shape.as_slice(), &spec.device).unwrap();
            let sigma = sv.schedule().sigma(0).unwrap();
            sv.start(&policy.fresh_latent(0, k, &eps, sigma).unwrap(), 0).unwrap()
        })
        .collect();
    let input = step_input(&solvers, &states);

    let forward = |input: &StepInput| {
        let (h, ctx) = policy.embed(0, input, &cond).unwrap();
        let h = policy.blocks(0, h, 0..l, &ctx, &cond).unwrap();
        policy.output(0, h, &ctx, input, &cond).unwrap()
    };
    c.bench_function(&format!("dit_forward/{id}"), |b| b.iter(|| black_box(forward(&input))));

    // The layer state of a full step at stage 0, then a reuse step at stage 1.
    let (h0, ctx) = policy.embed(0, &input, &cond).unwrap();
    let h_q = policy.blocks(0, h0, 0..q, &ctx, &cond).unwrap();
    let h_s = policy.blocks(0, h_q.clone(), q..s, &ctx, &cond).unwrap();
    let h_e = policy.blocks(0, h_s.clone(), s..e, &ctx, &cond).unwrap();
    let retained = LayerState { probe: h_s.sub(&h_q).unwrap(), middle: h_e.sub(&h_s).unwrap() };
    let out = forward(&input);
    let next: Vec<SolverState> =
        solvers.iter().zip(&states).zip(&out).map(|((sv, st), o)| sv.step(st, o).unwrap()).collect();
    let input1 = step_input(&solvers, &next);
    let gate = RrGate::from(&profile.rr);
    let skipped = |input: &StepInput| {
        let (h, ctx) = policy.embed(0, input, &cond).unwrap();
        let h_q = policy.blocks(0, h, 0..q, &ctx, &cond).unwrap();
        let h_s = policy.blocks(0, h_q.clone(), q..s, &ctx, &cond).unwrap();
        let probe: Hidden = h_s.sub(&h_q).unwrap();
        let read = gate_read(&probe, &retained).unwrap();
        let gates: Vec<_> = probe.names().zip(&read.grams).map(|(st, g)| gate.evaluate(st, *g)).collect();
        let h_e = reuse(&h_s, &retained, &gates).unwrap();
        let h = policy.blocks(0, h_e, e..l, &ctx, &cond).unwrap();
        policy.output(0, h, &ctx, input, &cond).unwrap()
    };
    c.bench_function(&format!("rr_skipped_step/{id}"), |b| b.iter(|| black_box(skipped(&input1))));

    c.bench_function(&format!("solver_step/{id}"), |b| {
        b.iter(|| black_box(solvers[0].step(&states[0], &out[0]).unwrap()))
    });

    let mut predicted = Observation::new(1);
    for (name, x) in obs.fields() {
        predicted.insert(name, x.affine(1.0, 0.01).unwrap());
    }
    let components = &profile.or.component;
    c.bench_function(&format!("or_score/{id}"), |b| {
        b.iter(|| {
            let inputs = policy.score_inputs(&predicted, &obs).unwrap();
            black_box(consistency(&inputs, components).unwrap())
        })
    });
}

fn benches(c: &mut Criterion) {
    let opts = BuildOptions::cpu(Size::Tiny, 195);
    let mut b = build::cosmos(&opts).unwrap().policy;
    bench_model(c, "cosmos", b.adapter_for(INSTRUCTION).unwrap(), b.profile());
    let mut b = build::fastwam(&opts).unwrap().policy;
    bench_model(c, "fastwam", b.adapter_for(INSTRUCTION).unwrap(), b.profile());
    let mut b = build::motus(&opts).unwrap().policy;
    bench_model(c, "motus", b.adapter_for(INSTRUCTION).unwrap(), b.profile());
}

criterion_group! {
    name = cpu;
    config = Criterion::default().sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(2));
    targets = benches
}
criterion_main!(cpu);
