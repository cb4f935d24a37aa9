//! Golden trajectories without a model: feed each recorded model output into the solver and
//! compare every recorded latent (CONVENTIONS.md: trajectory tolerance 1e-4 relative L2).
//! Run with `--nocapture` to see the measured errors.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use wamachine_solver::{
    FlowConfig, FlowEuler, History, KarrasConfig, ResMultistep, SchedulePrecision, Solver, SolverState,
};

const TRAJECTORY_TOL: f64 = 1e-4;

type Golden = HashMap<String, Tensor>;

fn load(model: &str, file: &str) -> Golden {
    let path = format!("{}/../../tests/golden/{model}/{file}", env!("CARGO_MANIFEST_DIR"));
    candle_core::safetensors::load(&path, &Device::Cpu).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn get<'a>(g: &'a Golden, name: &str) -> &'a Tensor {
    g.get(name).unwrap_or_else(|| panic!("golden tensor `{name}` missing"))
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

/// Compares `got` with golden tensor `name`: ‖a − b‖₂/‖b‖₂ ≤ 1e-4; prints rel-L2 and max-abs.
/// Returns the relative error.
fn check(g: &Golden, name: &str, got: &Tensor) -> f64 {
    let want = get(g, name);
    assert_eq!(got.elem_count(), want.elem_count(), "{name}: element count");
    let (a, b) = (values(got), values(want));
    let diff2: f64 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
    let norm2: f64 = b.iter().map(|y| y * y).sum();
    let max_abs = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    let rel = (diff2 / norm2).sqrt();
    println!("{name:<28} rel-L2 {rel:.3e}  max-abs {max_abs:.3e}");
    assert!(rel <= TRAJECTORY_TOL, "{name}: rel-L2 {rel:e} > {TRAJECTORY_TOL:e}");
    rel
}

/// The Fast-WAM / Motus frame-0 reset: video latent frame 0 (dim 2 of [B, C, F, H, W]) := obs.
fn frame0_reset(obs: Tensor) -> impl Fn(Tensor, usize) -> candle_core::Result<Tensor> {
    move |x: Tensor, _stage: usize| {
        let frames = x.dim(2)?;
        Tensor::cat(&[&obs, &x.narrow(2, 1, frames - 1)?], 2)
    }
}

#[test]
fn cosmos_res_trajectory() {
    let g = load("cosmos", "io.safetensors");
    let solver = ResMultistep::new(KarrasConfig::cosmos_libero()).unwrap();
    let sched = solver.schedule();
    for (k, want) in values(get(&g, "smp.sigmas")).into_iter().enumerate() {
        assert_eq!(sched.sigma(k).unwrap(), want, "σ_{k} (float64, bitwise)");
        let sigma_f32 = values(get(&g, &format!("smp.call{k}.sigma")))[0];
        assert_eq!(f64::from(sched.sigma(k).unwrap() as f32), sigma_f32);
    }
    // den.* is a denoiser call at σ_2: its net timesteps are 0 (conditioning) or t_2
    assert_eq!(values(get(&g, "den.net_timesteps"))[2], sched.time_input(2).unwrap());

    // Initial state σ_0·ε.
    let eps = get(&g, "smp.in.eps");
    check(&g, "smp.in.x_sigma_max", &eps.affine(sched.sigma(0).unwrap(), 0.0).unwrap());

    // One uninterrupted run: x_in_k is the float32 view of the float64 state.
    let mut state = solver.start(get(&g, "smp.call0.x_in"), 0).unwrap();
    let mut worst: f64 = 0.0;
    for k in 0..5 {
        let x_in = solver.model_input(&state).unwrap();
        worst = worst.max(check(&g, &format!("smp.call{k}.x_in"), &x_in));
        state = solver.step(&state, get(&g, &format!("smp.call{k}.x0"))).unwrap();
    }
    assert!(solver.is_done(&state));
    let sample = solver.sample(&state).unwrap();
    assert_eq!(sample.dtype(), DType::F64);
    worst = worst.max(check(&g, "smp.out", &sample.to_dtype(DType::F32).unwrap()));
    println!("cosmos chained run: worst rel-L2 {worst:.3e}");

    // Step by step from each recorded x_in_k with the recorded history x0_{k−1}.
    let mut worst: f64 = 0.0;
    for k in 0..4 {
        let x_in = get(&g, &format!("smp.call{k}.x_in")).clone();
        let history = if k == 0 {
            History::Empty
        } else {
            History::PrevX0 {
                x0: get(&g, &format!("smp.call{}.x0", k - 1)).clone(),
                sigma: sched.sigma(k - 1).unwrap(),
            }
        };
        let entered = solver.resume(SolverState::new(k, x_in, history)).unwrap();
        let next = solver.step(&entered, get(&g, &format!("smp.call{k}.x0"))).unwrap();
        let name = format!("smp.call{}.x_in", k + 1);
        worst = worst.max(check(&g, &name, next.latent()));
    }
    println!("cosmos per-step from recorded x_in: worst rel-L2 {worst:.3e}");
}

#[test]
fn fastwam_video_and_action_trajectories() {
    let g = load("fastwam", "io.safetensors");
    let solver = FlowEuler::new(FlowConfig::fastwam()).unwrap();
    for branch in ["video", "action"] {
        let t = values(get(&g, &format!("infer.sched.{branch}.timesteps")));
        let d = values(get(&g, &format!("infer.sched.{branch}.deltas")));
        assert_eq!(solver.schedule().time_inputs(), t.as_slice(), "{branch} t_k bitwise");
        assert_eq!(solver.step_sizes(), d.as_slice(), "{branch} Δ_k bitwise");
    }
    let t = solver.schedule().time_inputs();
    assert_eq!(values(get(&g, "video.timestep"))[0], t[4]);
    assert_eq!(values(get(&g, "action.timestep"))[0], t[5]);

    // Video branch: frame 0 reset after every step, via the hook.
    let obs = get(&g, "in.first_frame_latent").clone();
    let video = solver.clone().with_post_step(frame0_reset(obs));
    let bare = solver.clone(); // no hook: reproduces x_out (before the reset)
    let mut state = video.start(get(&g, "infer.noise_video"), 0).unwrap();
    let mut worst: f64 = 0.0;
    for k in 0..10 {
        let x_in = video.model_input(&state).unwrap();
        worst = worst.max(check(&g, &format!("infer.video.x_in.{k}"), &x_in));
        let pred = get(&g, &format!("infer.video.pred.{k}"));
        let before_reset = bare.step(&state, pred).unwrap();
        worst = worst.max(check(&g, &format!("infer.video.x_out.{k}"), before_reset.latent()));
        state = video.step(&state, pred).unwrap();
    }
    worst = worst.max(check(&g, "infer.video.final", &video.sample(&state).unwrap()));
    check(&g, "video.x", get(&g, "infer.video.x_in.4"));
    println!("fastwam video: worst rel-L2 {worst:.3e}");
    // float32 `x + v·Δ` uses only correctly rounded IEEE operations: bit-exact everywhere.
    assert_eq!(worst, 0.0);

    // Action branch: its own solver instance, no hook.
    let action = solver;
    let mut state = action.start(get(&g, "infer.noise_action"), 0).unwrap();
    let mut worst: f64 = 0.0;
    for k in 0..10 {
        let x_in = action.model_input(&state).unwrap();
        worst = worst.max(check(&g, &format!("infer.action.x_in.{k}"), &x_in));
        state = action.step(&state, get(&g, &format!("infer.action.pred.{k}"))).unwrap();
        worst = worst.max(check(&g, &format!("infer.action.x_out.{k}"), state.latent()));
    }
    worst = worst.max(check(&g, "infer.action.final", &action.sample(&state).unwrap()));
    println!("fastwam action: worst rel-L2 {worst:.3e}");
    assert_eq!(worst, 0.0);
}

#[test]
fn motus_joint_trajectory() {
    let g = load("motus", "io.safetensors");
    let solver = FlowEuler::new(FlowConfig::motus()).unwrap();
    let sched = solver.schedule();
    assert_eq!(sched.sigmas(), values(get(&g, "sched.t")).as_slice());
    assert_eq!(solver.step_sizes(), values(get(&g, "sched.dt")).as_slice());
    for k in 0..10 {
        let t = values(get(&g, &format!("infer.t_scaled.{k}")))[0];
        assert_eq!(sched.time_input(k).unwrap(), t, "t_scaled.{k}");
    }
    let bf = FlowEuler::new(FlowConfig::motus().with_precision(SchedulePrecision::Bf16Linspace)).unwrap();
    assert_eq!(bf.schedule().sigmas(), values(get(&g, "sched.bf16.t")).as_slice());
    assert_eq!(bf.step_sizes(), values(get(&g, "sched.bf16.dt")).as_slice());
    let t_scaled = values(get(&g, "sched.bf16.t_scaled"));
    assert_eq!(bf.schedule().time_inputs(), &t_scaled[..10]);

    // Both branches share t; video resets frame 0 to the conditioning latent.
    let video = solver.clone().with_post_step(frame0_reset(get(&g, "in.cond_latent").clone()));
    let action = solver;
    let mut v = video.start(get(&g, "infer.noise_video"), 0).unwrap();
    let mut a = action.start(get(&g, "infer.noise_action"), 0).unwrap();
    let mut worst: f64 = 0.0;
    for k in 0..10 {
        worst = worst.max(check(&g, &format!("infer.video_latent.{k}"), v.latent()));
        worst = worst.max(check(&g, &format!("infer.action_latent.{k}"), a.latent()));
        v = video.step(&v, get(&g, &format!("infer.video_velocity.{k}"))).unwrap();
        a = action.step(&a, get(&g, &format!("infer.action_velocity.{k}"))).unwrap();
    }
    worst = worst.max(check(&g, "infer.video_latent.10", &video.sample(&v).unwrap()));
    worst = worst.max(check(&g, "infer.action_latent.10", &action.sample(&a).unwrap()));
    worst = worst.max(check(&g, "infer.actions", &action.sample(&a).unwrap()));
    println!("motus video + action: worst rel-L2 {worst:.3e}");
    assert_eq!(worst, 0.0);
}

#[test]
fn cosmos_bf16_time_inputs_match_full_size_constants() {
    let g = load("cosmos", "full_size_constants.safetensors");
    let bf = KarrasConfig::cosmos_libero().with_precision(SchedulePrecision::Bf16Inputs).schedule().unwrap();
    assert_eq!(bf.time_inputs(), values(get(&g, "t_5step_bf16")).as_slice());
    assert_eq!(&bf.sigmas()[..5], values(get(&g, "sigmas_5step")).as_slice());
}
