//! Property tests: any schedule, any entry stage, any pause point. A deterministic synthetic
//! "model" (output = f(latent, stage)) stands in for the DiT; comparisons are bit for bit.

use candle_core::{DType, Device, Tensor};
use proptest::prelude::*;
use wamachine_solver::{
    FlowConfig, FlowEuler, History, KarrasConfig, ResMultistep, SchedulePrecision, SeededNoise, Solver, SolverState,
};

#[derive(Clone, Copy, Debug)]
enum Method {
    Res(KarrasConfig),
    Euler(FlowConfig),
}

fn precision() -> impl Strategy<Value = SchedulePrecision> {
    prop_oneof![Just(SchedulePrecision::F32), Just(SchedulePrecision::Bf16Inputs)]
}

fn method() -> impl Strategy<Value = Method> {
    let res = (5.0f64..120.0, 0.05f64..4.9, 1.0f64..10.0, 2usize..=8, precision()).prop_map(
        |(sigma_max, sigma_min, rho, num_stages, precision)| {
            Method::Res(KarrasConfig { sigma_max, sigma_min, rho, num_stages, precision })
        },
    );
    let euler = (1usize..=12, 1.0f64..8.0, precision())
        .prop_map(|(num_steps, shift, precision)| Method::Euler(FlowConfig { num_steps, shift, precision }));
    prop_oneof![res, euler]
}

/// An idempotent hook like the frame-0 reset: row 0 of the latent := 0.25.
fn reset_row0(x: Tensor, _stage: usize) -> candle_core::Result<Tensor> {
    let row = Tensor::full(0.25f32, (1, x.dim(1)?), x.device())?.to_dtype(x.dtype())?;
    Tensor::cat(&[&row, &x.narrow(0, 1, x.dim(0)? - 1)?], 0)
}

/// A fresh solver instance (as another process or thread would build it).
fn solver(method: Method, hook: bool) -> Box<dyn Solver> {
    match (method, hook) {
        (Method::Res(c), false) => Box::new(ResMultistep::new(c).unwrap()),
        (Method::Res(c), true) => Box::new(ResMultistep::new(c).unwrap().with_post_step(reset_row0)),
        (Method::Euler(c), false) => Box::new(FlowEuler::new(c).unwrap()),
        (Method::Euler(c), true) => Box::new(FlowEuler::new(c).unwrap().with_post_step(reset_row0)),
    }
}

/// The synthetic model: sin(0.7·x) + 0.1·(stage + 1), on the model input (float32 for RES).
fn model(solver: &dyn Solver, state: &SolverState) -> Tensor {
    let x = solver.model_input(state).unwrap();
    x.affine(0.7, 0.0).unwrap().sin().unwrap().affine(1.0, 0.1 * (state.stage() + 1) as f64).unwrap()
}

/// Every state from `state` to the finished one (both included).
fn run(solver: &dyn Solver, mut state: SolverState) -> Vec<SolverState> {
    let mut states = vec![state.clone()];
    while !solver.is_done(&state) {
        state = solver.step(&state, &model(solver, &state)).unwrap();
        states.push(state.clone());
    }
    states
}

fn bits(t: &Tensor) -> (DType, Vec<usize>, Vec<u64>) {
    let v: Vec<f64> = t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    (t.dtype(), t.dims().to_vec(), v.iter().map(|x| x.to_bits()).collect())
}

fn assert_same(a: &SolverState, b: &SolverState) {
    assert_eq!(a.stage(), b.stage());
    assert_eq!(bits(a.latent()), bits(b.latent()), "latent at stage {}", a.stage());
    match (a.history(), b.history()) {
        (History::Empty, History::Empty) => {}
        (History::PrevX0 { x0: xa, sigma: sa }, History::PrevX0 { x0: xb, sigma: sb }) => {
            assert_eq!(sa.to_bits(), sb.to_bits());
            assert_eq!(bits(xa), bits(xb), "history x0 at stage {}", a.stage());
        }
        (ha, hb) => panic!("history differs at stage {}: {ha:?} vs {hb:?}", a.stage()),
    }
}

fn entry_latent(solver: &dyn Solver, seed: u64, stage: usize) -> Tensor {
    let eps = SeededNoise::new(seed).standard_normal((3, 4), &Device::Cpu).unwrap();
    let sigma = solver.schedule().sigma(stage).unwrap();
    eps.affine(sigma, 0.0).unwrap()
}

fn stage_of(fraction: f64, count: usize) -> usize {
    ((fraction * count as f64) as usize).min(count - 1)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// Pause at any stage p ≥ b0, snapshot by clone, resume on a fresh solver instance:
    /// identical to the uninterrupted run, bit for bit, every state and the sample.
    #[test]
    fn pause_clone_resume_equals_uninterrupted(
        m in method(), hook: bool, seed: u64, b0_at in 0.0f64..1.0, pause_at in 0.0f64..1.0,
    ) {
        let first = solver(m, hook);
        let n = first.schedule().num_stages();
        let b0 = stage_of(b0_at, n);
        let pause = b0 + stage_of(pause_at, n - b0 + 1);
        let x = entry_latent(first.as_ref(), seed, b0);
        let uninterrupted = run(first.as_ref(), first.start(&x, b0).unwrap());

        let mut state = first.start(&x, b0).unwrap();
        while state.stage() < pause {
            state = first.step(&state, &model(first.as_ref(), &state)).unwrap();
        }
        let snapshot = state.clone();
        drop((first, state));

        let second = solver(m, hook);
        let resumed = run(second.as_ref(), second.resume(snapshot).unwrap());
        prop_assert_eq!(resumed.len(), uninterrupted.len() - (pause - b0));
        for (a, b) in resumed.iter().zip(&uninterrupted[pause - b0..]) {
            assert_same(a, b);
        }
        let (sa, sb) = (second.sample(resumed.last().unwrap()).unwrap(),
                        second.sample(uninterrupted.last().unwrap()).unwrap());
        prop_assert_eq!(bits(&sa), bits(&sb));
    }

    /// Entering at b0 with the latent an uninterrupted run had at b0 plus its history (rebuilt
    /// from parts, as a retained state) reproduces that run's remaining states bit for bit.
    #[test]
    fn entering_with_history_reproduces_the_run(
        m in method(), hook: bool, seed: u64, b0_at in 0.0f64..1.0,
    ) {
        let s = solver(m, hook);
        let n = s.schedule().num_stages();
        let b0 = stage_of(b0_at, n);
        let full = run(s.as_ref(), s.start(&entry_latent(s.as_ref(), seed, 0), 0).unwrap());
        let at_b0 = &full[b0];
        let parts = SolverState::new(b0, at_b0.latent().clone(), at_b0.history().clone());
        let entered = run(s.as_ref(), s.resume(parts).unwrap());
        for (a, b) in entered.iter().zip(&full[b0..]) {
            assert_same(a, b);
        }
        prop_assert_eq!(entered.len(), full.len() - b0);
    }

    /// Without history the first update is first order, checked against values computed here
    /// from σ alone: RES `((σ_k − σ_{k+1})/σ_k)·x0 + (σ_{k+1}/σ_k)·x` (x0 itself at the clean
    /// call); Euler `x + (σ_{k+1} − σ_k)·v` in float32.
    #[test]
    fn entering_without_history_is_first_order(m in method(), seed: u64, b0_at in 0.0f64..1.0) {
        let s = solver(m, false);
        let n = s.schedule().num_stages();
        let b0 = stage_of(b0_at, n);
        let entered = s.start(&entry_latent(s.as_ref(), seed, b0), b0).unwrap();
        prop_assert!(matches!(entered.history(), History::Empty));
        let out = model(s.as_ref(), &entered);
        let next = s.step(&entered, &out).unwrap();
        let x: Vec<f64> = entered.latent().flatten_all().unwrap().to_dtype(DType::F64).unwrap()
            .to_vec1().unwrap();
        let o: Vec<f64> = out.flatten_all().unwrap().to_dtype(DType::F64).unwrap()
            .to_vec1().unwrap();
        let got: Vec<f64> = next.latent().flatten_all().unwrap().to_dtype(DType::F64).unwrap()
            .to_vec1().unwrap();
        let sigmas = s.schedule().sigmas();
        let (sigma, sigma_next) = (sigmas[b0], sigmas[b0 + 1]);
        let want: Vec<f64> = match m {
            Method::Res(_) if b0 + 1 == n => o.clone(),
            Method::Res(_) => x.iter().zip(&o)
                .map(|(x, x0)| x0 * ((sigma - sigma_next) / sigma) + x * (sigma_next / sigma))
                .collect(),
            Method::Euler(c) => {
                let delta = match c.precision {
                    SchedulePrecision::F32 => (sigma_next as f32) - (sigma as f32),
                    _ => half::bf16::from_f32((sigma_next as f32) - (sigma as f32)).to_f32(),
                };
                x.iter().zip(&o).map(|(x, v)| f64::from(*x as f32 + *v as f32 * delta)).collect()
            }
        };
        prop_assert_eq!(got, want);
    }
}
