//! End-to-end properties of the task: determinism, continuity of observations, the expert
//! solves it, the baselines do not, and demonstrations have the Cosmos training shape.

use wamachine_sim::{
    demonstrate, evaluate, Controller, DemoConfig, EpisodeSpec, Expert, Goal, OpenLoop, RandomController, Split,
    TaskConfig, TaskObservation, World, NUM_GOALS,
};

/// Held-out episodes the success-rate checks run on.
const EPISODES: u64 = 300;

fn cfg() -> TaskConfig {
    TaskConfig::reacher()
}

/// A fixed, policy-independent action sequence (a slow spiral).
fn scripted(step: usize) -> [f32; 2] {
    let a = step as f32 * 0.3;
    [a.cos() * 0.8, a.sin() * 0.8]
}

fn trace(spec: EpisodeSpec, steps: usize, action: impl Fn(usize) -> [f32; 2]) -> Vec<(TaskObservation, Vec<[f64; 2]>)> {
    let mut w = World::new(&cfg(), spec).unwrap();
    (0..steps)
        .map(|t| {
            let obs = w.observe();
            let targets = Goal::ALL.iter().map(|&g| w.target_position(g)).collect();
            w.step(action(t));
            (obs, targets)
        })
        .collect()
}

#[test]
fn same_seed_same_episode_bit_for_bit() {
    let spec = EpisodeSpec::of(Split::Heldout, 17);
    let a = trace(spec, 60, scripted);
    let b = trace(spec, 60, scripted);
    assert_eq!(a, b);
    let other = trace(EpisodeSpec::of(Split::Heldout, 18), 60, scripted);
    assert_ne!(a[0].0.image, other[0].0.image);
}

#[test]
fn hidden_motion_does_not_depend_on_the_actions() {
    // The targets (and the random draws behind them) are exogenous: two policies meet the
    // same world on the same seed.
    let spec = EpisodeSpec::of(Split::Train, 4);
    let a = trace(spec, 80, scripted);
    let b = trace(spec, 80, |_| [-1.0, 0.3]);
    for ((_, ta), (_, tb)) in a.iter().zip(&b) {
        assert_eq!(ta, tb);
    }
    assert_ne!(a[40].0.proprio, b[40].0.proprio);
}

#[test]
fn observations_are_continuous() {
    let c = cfg();
    let vmax = c.agent_max_speed;
    // Bounds from the dynamics: the agent moves at most √2·v_max + wind per step, a target at
    // most its speed plus the repulsion push; one rendered pixel is 2/size arena units.
    let max_agent_step = 2f64.sqrt() * vmax + c.wind.hi + 1e-9;
    let max_target_step = c.target_speed.hi + c.target_repulsion + 1e-9;
    let size = c.image_size as f64;
    let mut tightness = 0f64;
    let (mut worst_primary, mut worst_wrist, mut worst_agent) = (0f32, 0f32, 0f64);
    let (mut sum_primary, mut sum_wrist, mut pairs) = (0f64, 0f64, 0usize);
    for i in 0..20 {
        let spec = EpisodeSpec::of(Split::Heldout, i);
        let steps = trace(spec, 100, |t| scripted(t + i as usize));
        for pair in steps.windows(2) {
            let ((o0, t0), (o1, t1)) = (&pair[0], &pair[1]);
            let dp = ((o1.proprio[0] - o0.proprio[0]) as f64).hypot((o1.proprio[1] - o0.proprio[1]) as f64);
            assert!(dp <= max_agent_step, "agent jumped {dp}");
            worst_agent = worst_agent.max(dp);
            for (q0, q1) in t0.iter().zip(t1) {
                let dq = (q1[0] - q0[0]).hypot(q1[1] - q0[1]);
                assert!(dq <= max_target_step, "target jumped {dq}");
            }
            // Velocity changes by at most lag·(v_max·|a| + |v|) ≤ 2·lag per axis (units of v_max).
            for k in 2..4 {
                assert!((o1.proprio[k] - o0.proprio[k]).abs() <= 2.0 * c.agent_lag as f32 + 1e-6);
            }
            // Swept-edge bound of the renderer: a disk of radius R px moving d px changes the
            // coverage image by at most 2πR·d in L1 (its one-pixel ramp is 1-Lipschitz), blending
            // adds the objects' changes at most, colour contrasts are ≤ 1. The wrist camera moves
            // with the agent: targets move relative to it, and the arena edge (≤ 2 sides of the
            // window visible) sweeps with the agent's displacement. 10% + 1 px for the sampling.
            let da = [(o1.proprio[0] - o0.proprio[0]) as f64, (o1.proprio[1] - o0.proprio[1]) as f64];
            let moves: Vec<[f64; 2]> = t0.iter().zip(t1).map(|(q0, q1)| [q1[0] - q0[0], q1[1] - q0[1]]).collect();
            let tau = std::f64::consts::TAU;
            let (px, px_w) = (2.0 / size, 2.0 * c.wrist_half_width / size);
            let primary_bound = moves.iter().map(|m| tau * c.target_radius / px * m[0].hypot(m[1]) / px).sum::<f64>()
                + tau * c.agent_radius / px * da[0].hypot(da[1]) / px;
            let wrist_bound = moves
                .iter()
                .map(|m| tau * c.target_radius / px_w * (m[0] - da[0]).hypot(m[1] - da[1]) / px_w)
                .sum::<f64>()
                + 2.0 * size * da[0].hypot(da[1]) / px_w;
            let l1 = |x: &wamachine_sim::Frame, y: &wamachine_sim::Frame, ch: usize| {
                let n = x.size() * x.size();
                x.data()[ch * n..(ch + 1) * n]
                    .iter()
                    .zip(&y.data()[ch * n..(ch + 1) * n])
                    .map(|(u, v)| (u - v).abs() as f64)
                    .sum::<f64>()
            };
            for ch in 0..3 {
                let (lp, lw) = (l1(&o0.image, &o1.image, ch), l1(&o0.wrist, &o1.wrist, ch));
                assert!(lp <= 1.1 * primary_bound + 1.0, "primary channel {ch}: L1 {lp} > bound {primary_bound}");
                assert!(lw <= 1.1 * wrist_bound + 1.0, "wrist channel {ch}: L1 {lw} > bound {wrist_bound}");
                tightness = tightness.max(lp / (1.1 * primary_bound + 1.0));
            }
            let (p, w) = (o0.image.rmse(&o1.image), o0.wrist.rmse(&o1.wrist));
            worst_primary = worst_primary.max(p);
            worst_wrist = worst_wrist.max(w);
            sum_primary += p as f64;
            sum_wrist += w as f64;
            pairs += 1;
        }
    }
    assert!(worst_agent > 0.5 * vmax, "the agent barely moved: {worst_agent}");
    // Unrelated frames (the first frames of different episodes) for scale.
    let firsts: Vec<TaskObservation> =
        (100..120).map(|i| World::new(&c, EpisodeSpec::of(Split::Heldout, i)).unwrap().observe()).collect();
    let (mut far_primary, mut far_wrist) = (0f64, 0f64);
    for pair in firsts.windows(2) {
        far_primary += pair[0].image.rmse(&pair[1].image) as f64 / 19.0;
        far_wrist += pair[0].wrist.rmse(&pair[1].wrist) as f64 / 19.0;
    }
    let (mean_primary, mean_wrist) = (sum_primary / pairs as f64, sum_wrist / pairs as f64);
    println!(
        "per-step RMSE primary mean {mean_primary:.4} max {worst_primary:.4}, wrist mean {mean_wrist:.4} max {worst_wrist:.4}; unrelated primary {far_primary:.4}, wrist {far_wrist:.4}"
    );
    println!("largest primary L1 change / its bound: {tightness:.3}");
    // Consecutive frames are much closer than unrelated ones.
    assert!(mean_primary < 0.5 * far_primary && mean_wrist < 0.5 * far_wrist);
}

#[test]
fn expert_solves_the_task() {
    let specs = EpisodeSpec::range(Split::Heldout, 0, EPISODES);
    let eval = evaluate(&cfg(), &specs, &mut Expert::default()).unwrap();
    println!("expert: {:.1}% over {} episodes", 100.0 * eval.success_rate, eval.episodes);
    assert!(eval.success_rate >= 0.95, "expert success {}", eval.success_rate);
    // Every goal is solved, not just the easy ones.
    for g in Goal::ALL {
        let (n, s) =
            eval.outcomes.iter().filter(|o| o.spec.goal == g).fold((0, 0), |(n, s), o| (n + 1, s + o.success as usize));
        assert!(s as f64 >= 0.95 * n as f64, "{g:?}: {s}/{n}");
    }
}

#[test]
fn open_loop_and_random_fail() {
    let specs = EpisodeSpec::range(Split::Heldout, 0, EPISODES);
    let open = evaluate(&cfg(), &specs, &mut OpenLoop::new(Expert::default())).unwrap();
    let random = evaluate(&cfg(), &specs, &mut RandomController::default()).unwrap();
    println!("open-loop expert: {:.1}%, random: {:.1}%", 100.0 * open.success_rate, 100.0 * random.success_rate);
    assert!(open.success_rate <= 0.30, "open-loop success {}", open.success_rate);
    assert!(random.success_rate <= 0.30, "random success {}", random.success_rate);
}

#[test]
fn the_instruction_matters() {
    // The expert sent to the wrong colour: reaching some target is not enough.
    struct WrongGoal(Expert);
    impl Controller for WrongGoal {
        fn name(&self) -> String {
            "wrong-goal".into()
        }
        fn act(&mut self, _: &TaskObservation, w: &World) -> Result<Vec<[f32; 2]>, wamachine_sim::ControllerError> {
            let wrong = Goal::from_index((w.goal().index() + 1) % NUM_GOALS).unwrap();
            Ok(self.0.plan(w.config(), w.agent_position(), w.agent_velocity(), w.target_position(wrong)))
        }
    }
    let specs = EpisodeSpec::range(Split::Heldout, 0, EPISODES);
    let eval = evaluate(&cfg(), &specs, &mut WrongGoal(Expert::default())).unwrap();
    assert!(eval.success_rate <= 0.10, "wrong-goal success {}", eval.success_rate);
}

#[test]
fn open_loop_sees_only_the_first_observation() {
    // After the first call the wrapped policy must see only the belief: feeding unrelated
    // "real" observations and worlds afterwards must not change a single chunk.
    struct Recorder(Vec<Vec<[f32; 2]>>);
    impl Controller for Recorder {
        fn name(&self) -> String {
            "recorder".into()
        }
        fn act(&mut self, obs: &TaskObservation, w: &World) -> Result<Vec<[f32; 2]>, wamachine_sim::ControllerError> {
            let chunk =
                Expert::default().plan(w.config(), w.agent_position(), w.agent_velocity(), w.target_position(obs.goal));
            self.0.push(chunk.clone());
            Ok(chunk)
        }
    }
    let c = cfg();
    let spec = EpisodeSpec::of(Split::Heldout, 2);
    let world = World::new(&c, spec).unwrap();
    let mut open = OpenLoop::new(Recorder(Vec::new()));
    open.reset(&spec);
    let first = world.observe();
    open.act(&first, &world).unwrap();
    // Later calls get garbage "real" observations and a garbage world: the chunks must not change.
    let mut junk = World::new(&c, EpisodeSpec::of(Split::Train, 99)).unwrap();
    for _ in 0..3 {
        junk.step([1.0, 1.0]);
        open.act(&junk.observe(), &junk).unwrap();
    }
    let mut reference = OpenLoop::new(Recorder(Vec::new()));
    reference.reset(&spec);
    reference.act(&first, &world).unwrap();
    for _ in 0..3 {
        reference.act(&first, &world).unwrap();
    }
    assert_eq!(open.into_inner().0, reference.into_inner().0);
}

#[test]
fn demonstrations_have_the_training_layout() {
    let c = cfg();
    let demo = DemoConfig::default();
    for spec in EpisodeSpec::range(Split::Train, 0, 12) {
        let (samples, outcome) = demonstrate(&c, &demo, spec, &mut Expert::default()).unwrap();
        assert!(outcome.success);
        assert_eq!(samples.len(), outcome.replans);
        for (k, s) in samples.iter().enumerate() {
            assert_eq!(s.step, k * c.chunk);
            assert_eq!(s.actions.len(), c.chunk);
            assert_eq!(s.future.step, s.step + c.chunk);
            assert!((0.0..=1.0).contains(&s.value));
            assert_eq!(s.observation.goal, spec.goal);
            // The future observation is the next sample's observation.
            if let Some(next) = samples.get(k + 1) {
                assert_eq!(next.observation, s.future);
            }
        }
        // Value rises toward success and is 1 for the chunk that ends after it.
        assert!(samples.windows(2).all(|w| w[0].value < w[1].value || w[1].value == 1.0));
        assert_eq!(samples.last().unwrap().value, 1.0);
        // Replaying the recorded actions reproduces the recorded future.
        let mut w = World::new(&c, spec).unwrap();
        for s in &samples {
            assert_eq!(w.observe(), s.observation);
            for &a in &s.actions {
                w.step(a);
            }
            assert_eq!(w.observe(), s.future);
        }
    }
}
