//! How the model crates and the stateful runtime drive the solvers (the stage counts of
//! wamachine-profiles.md §4), and the typed errors for bad input.

use candle_core::{DType, Device, Tensor};
use wamachine_solver::{
    FlowConfig, FlowEuler, History, KarrasConfig, ResMultistep, SeededNoise, Solver, SolverError, SolverState,
};

type R<T> = Result<T, Box<dyn std::error::Error>>;

/// Steps `state` to the end with `model(input, time input)`; returns the finished state and
/// the number of model calls.
fn finish(
    solver: &dyn Solver,
    mut state: SolverState,
    model: impl Fn(&Tensor, f64) -> candle_core::Result<Tensor>,
) -> R<(SolverState, usize)> {
    let mut calls = 0;
    while !solver.is_done(&state) {
        let t = solver.schedule().time_input(state.stage())?;
        let out = model(&solver.model_input(&state)?, t)?;
        state = solver.step(&state, &out)?;
        calls += 1;
    }
    Ok((state, calls))
}

/// N(v) = v / sqrt(mean(v²)), the TR direction normalization.
fn unit_rms(v: &Tensor) -> R<Tensor> {
    let rms = v.sqr()?.mean_all()?.sqrt()?;
    Ok(v.broadcast_div(&rms)?)
}

/// The frame-0 reset the Fast-WAM / Motus crates supply: latent frame 0 (dim 2) := obs.
fn frame0_reset(obs: Tensor) -> impl Fn(Tensor, usize) -> candle_core::Result<Tensor> {
    move |x: Tensor, _stage: usize| {
        let frames = x.dim(2)?;
        Tensor::cat(&[&obs.to_dtype(x.dtype())?, &x.narrow(2, 1, frames - 1)?], 2)
    }
}

#[test]
fn cosmos_native_then_remap_then_rebind() -> R<()> {
    let dev = Device::Cpu;
    let solver = ResMultistep::new(KarrasConfig::cosmos_libero())?;
    let sched = solver.schedule().clone();
    // Stands in for the model crate's rectified-flow denoiser D(x, σ) → x0 (float32 in and out).
    let denoiser = |x: &Tensor, _t: f64| x.affine(0.05, 0.1);

    // First replan: fresh noise σ_0·ε, 5 calls; retain stage r = 3.
    let eps = SeededNoise::new(195).standard_normal((1, 16, 3, 8, 8), &dev)?;
    let mut state = solver.start(&eps.affine(sched.sigma(0)?, 0.0)?, 0)?;
    let mut retained = None;
    let mut calls = 0;
    while !solver.is_done(&state) {
        if state.stage() == 3 {
            retained = Some(state.clone()); // snapshot = clone
        }
        let x0 = denoiser(&solver.model_input(&state)?, sched.time_input(state.stage())?)?;
        state = solver.step(&state, &x0)?;
        calls += 1;
    }
    assert_eq!(calls, 5);
    let x_bar = solver.sample(&state)?; // float64, the clean call's x0
    let x_r = retained.expect("stage 3 visited");
    assert_eq!(sched.sigma(3)?, 9.618250562522087);

    // TR: d = N((x_r − x̄)/σ_r); enter b0 = 2 at x̄ + σ_b0·d without history → 3 calls.
    let d = unit_rms(&(x_r.latent() - &x_bar)?.affine(1.0 / sched.sigma(3)?, 0.0)?)?;
    let init = (&x_bar + d.affine(sched.sigma(2)?, 0.0)?)?;
    let entered = solver.start(&init, 2)?;
    assert!(matches!(entered.history(), History::Empty));
    let (_, refresh_calls) = finish(&solver, entered.clone(), denoiser)?;
    assert_eq!(refresh_calls, 3);

    // OR: the anticipatory prefix runs 1 call under ĉ and retains latent + x0 history; on accept
    // the runtime resumes it under the real condition for the remaining 2 calls.
    let prefix = solver.step(&entered, &denoiser(&solver.model_input(&entered)?, 0.0)?)?;
    assert!(matches!(prefix.history(), History::PrevX0 { .. }));
    let (_, rest) = finish(&solver, solver.resume(prefix)?, denoiser)?;
    assert_eq!(rest, 2);
    Ok(())
}

#[test]
fn fastwam_video_then_action_with_remap() -> R<()> {
    let dev = Device::Cpu;
    let obs = SeededNoise::new(1).standard_normal((1, 16, 1, 4, 8), &dev)?;
    let video = FlowEuler::new(FlowConfig::fastwam())?.with_post_step(frame0_reset(obs.clone()));
    let action = FlowEuler::new(FlowConfig::fastwam())?;
    let velocity = |x: &Tensor, t: f64| x.affine(1e-3 * t, 0.0);

    // Native: 10 video calls (frame 0 reset after each), then 10 action calls.
    let mut noise = SeededNoise::new(42);
    let xv = noise.standard_normal((1, 16, 3, 4, 8), &dev)?;
    let xa = noise.standard_normal((1, 8, 7), &dev)?;
    let mut v = video.start(&xv, 0)?; // the hook puts obs into frame 0
    let mut v_r = None;
    while !video.is_done(&v) {
        if v.stage() == 5 {
            v_r = Some(v.clone()); // retain video stage r = 5 (σ ≈ 0.83333)
        }
        let t = video.schedule().time_input(v.stage())?;
        v = video.step(&v, &velocity(&video.model_input(&v)?, t)?)?;
    }
    let v_bar = video.sample(&v)?;
    let frame0 = (v_bar.narrow(2, 0, 1)? - &obs)?.abs()?.sum_all()?.to_scalar::<f32>()?;
    assert_eq!(frame0, 0.0);
    let (a_done, action_calls) = finish(&action, action.start(&xa, 0)?, velocity)?;
    assert_eq!(action_calls, 10);
    assert_eq!(action.sample(&a_done)?.dims(), &[1, 8, 7]);

    // Next replan, video TR: enter stage 4 (σ ≈ 0.88235) → 6 calls.
    let sched = video.schedule();
    let d = unit_rms(&(v_r.unwrap().latent() - &v_bar)?.affine(1.0 / sched.sigma(5)?, 0.0)?)?;
    let init = (&v_bar + d.affine(sched.sigma(4)?, 0.0)?)?;
    let (_, video_calls) = finish(&video, video.start(&init, 4)?, velocity)?;
    assert_eq!(video_calls, 6);
    // Action TR enters stage 5 → 5 calls.
    let (_, action_calls) = finish(&action, action.start(&xa.affine(0.83, 0.0)?, 5)?, velocity)?;
    assert_eq!(action_calls, 5);
    Ok(())
}

#[test]
fn motus_joint_branches_share_the_schedule() -> R<()> {
    let dev = Device::Cpu;
    let c0 = SeededNoise::new(3).standard_normal((1, 8, 1, 4, 6), &dev)?;
    let video = FlowEuler::new(FlowConfig::motus())?.with_post_step(frame0_reset(c0));
    let action = FlowEuler::new(FlowConfig::motus())?;
    // One joint network call returns both velocities.
    let network = |xv: &Tensor, xa: &Tensor, t: f64| -> candle_core::Result<(Tensor, Tensor)> {
        Ok((xv.affine(1e-3 * t, 0.0)?, xa.affine(-1e-3 * t, 0.0)?))
    };

    // Rebinding: enter both at stage 3 (t = 0.7); remaining 7 joint calls.
    assert_eq!(video.schedule().sigma(3)?, f64::from(0.7f32));
    let mut noise = SeededNoise::new(9);
    let sigma = video.schedule().sigma(3)?;
    let mut v = video.start(&noise.standard_normal((1, 8, 3, 4, 6), &dev)?.affine(sigma, 0.0)?, 3)?;
    let mut a = action.start(&noise.standard_normal((1, 16, 14), &dev)?.affine(sigma, 0.0)?, 3)?;
    let mut calls = 0;
    while !video.is_done(&v) {
        let t = video.schedule().time_input(v.stage())?;
        let (vv, va) = network(&video.model_input(&v)?, &action.model_input(&a)?, t)?;
        (v, a) = (video.step(&v, &vv)?, action.step(&a, &va)?);
        calls += 1;
    }
    assert!(action.is_done(&a));
    assert_eq!(calls, 7);
    Ok(())
}

/// Entering at b0 without history uses the first-order update with (σ_b0, σ_b0+1); numbers
/// computed by hand: (σ_2 − σ_3)/σ_2 = 0.5413863819728755, σ_3/σ_2 = 0.4586136180271246.
#[test]
fn cosmos_entry_without_history_hand_computed() -> R<()> {
    let solver = ResMultistep::new(KarrasConfig::cosmos_libero())?;
    let x = Tensor::new(&[20.0f32, -10.0], &Device::Cpu)?;
    let x0 = Tensor::new(&[0.5f32, -1.0], &Device::Cpu)?;
    let next = solver.step(&solver.start(&x, 2)?, &x0)?;
    assert_eq!(next.stage(), 3);
    let got = next.latent().to_vec1::<f64>()?;
    for (g, w) in got.iter().zip([9.442965551528928, -5.127522562244121]) {
        assert!(((g - w) / w).abs() < 1e-12, "{g} vs {w}");
    }
    match next.history() {
        History::PrevX0 { sigma, .. } => assert_eq!(*sigma, 20.97244866800536),
        History::Empty => panic!("the step must record x0_2"),
    }
    Ok(())
}

#[test]
fn bad_input_gives_typed_errors() -> R<()> {
    let dev = Device::Cpu;
    let res = ResMultistep::new(KarrasConfig::cosmos_libero())?;
    let euler = FlowEuler::new(FlowConfig::fastwam())?;
    let x = Tensor::ones((2, 3), DType::F32, &dev)?;

    let e = res.start(&x, 5).unwrap_err();
    assert!(matches!(e, SolverError::StageOutOfRange { stage: 5, limit: 5 }), "{e}");
    let e = euler.resume(SolverState::new(11, x.clone(), History::Empty)).unwrap_err();
    assert!(matches!(e, SolverError::StageOutOfRange { stage: 11, limit: 11 }), "{e}");

    let e = euler.start(&Tensor::ones((2, 3), DType::U32, &dev)?, 0).unwrap_err();
    assert!(matches!(e, SolverError::UnsupportedDType { what: "latent", .. }), "{e}");

    let state = euler.start(&x, 9)?;
    let e = euler.step(&state, &Tensor::ones((3, 2), DType::F32, &dev)?).unwrap_err();
    assert!(matches!(e, SolverError::ShapeMismatch { what: "model output", .. }), "{e}");

    let e = euler.sample(&state).unwrap_err();
    assert!(matches!(e, SolverError::NotFinished { stage: 9, num_stages: 10 }), "{e}");

    let done = euler.step(&state, &x)?;
    let e = euler.step(&done, &x).unwrap_err();
    assert!(matches!(e, SolverError::Finished { stage: 10, num_stages: 10 }), "{e}");
    assert!(matches!(euler.model_input(&done), Err(SolverError::Finished { .. })));

    // Non-finite model output: reported with the count, the state is not advanced.
    let nan = Tensor::new(&[[1.0f32, f32::NAN, 2.0], [f32::INFINITY, 0.0, 0.0]], &dev)?;
    let e = euler.step(&state, &nan).unwrap_err();
    assert!(matches!(e, SolverError::NonFinite { stage: 9, count: 2 }), "{e}");
    let e = res.step(&res.start(&x, 0)?, &nan).unwrap_err();
    assert!(matches!(e, SolverError::NonFinite { stage: 0, count: 2 }), "{e}");
    // With the check off (the runtime counts host reads) the value passes through.
    let unchecked = euler.clone().with_finite_check(false).step(&state, &nan)?;
    assert!(unchecked.latent().to_vec2::<f32>()?[0][1].is_nan());

    // Histories a solver cannot continue.
    let x0 = History::PrevX0 { x0: x.clone(), sigma: 1.0 };
    let e = res.resume(SolverState::new(2, x.clone(), x0.clone())).unwrap_err();
    assert!(matches!(e, SolverError::InvalidHistory { stage: 2, .. }), "{e}");
    let e = euler.resume(SolverState::new(2, x.clone(), x0)).unwrap_err();
    assert!(matches!(e, SolverError::InvalidHistory { stage: 2, .. }), "{e}");
    let wrong = History::PrevX0 { x0: Tensor::ones(6, DType::F32, &dev)?, sigma: 80.0 };
    let e = res.resume(SolverState::new(1, x.clone(), wrong)).unwrap_err();
    assert!(matches!(e, SolverError::ShapeMismatch { what: "history x0", .. }), "{e}");

    // A failing hook surfaces as the tensor error it returned.
    let failing = euler.clone().with_post_step(|x: Tensor, _: usize| x.narrow(0, 5, 1));
    assert!(matches!(failing.start(&x, 0), Err(SolverError::Candle(_))));
    Ok(())
}
