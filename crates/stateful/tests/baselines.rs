//! The baseline accelerators on the engine, against the synthetic models of `common`: each
//! method's defining rule — RTI-DP's warm start and one-action execution, RTC's frozen prefix
//! and its guidance direction against a finite difference, VLA-Cache's reused rows, BAC's
//! schedule counts — with a model wrapper that records what the engine fed it.

mod common;

use std::ops::Range;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Tensor, Var};
use common::*;
use wamachine_core::{Hidden, Stream};
use wamachine_solver::Solver;
use wamachine_stateful::baselines::bac::{update_table, Calibration};
use wamachine_stateful::baselines::rtc::guidance_direction;
use wamachine_stateful::baselines::rti_dp::{advance_rows, relax};
use wamachine_stateful::*;

const JOINT_BASELINES: &str = r#"
[baselines.rti_dp]
execute = 1
branch = [ { name = "joint", entry_stage = 4, steps = 1, renoise = false, relaxation = 0.8, warm = { joint = "actions" } } ]
[baselines.rtc]
delay = 1
execute = 2
max_guidance = 5.0
schedule = "exp"
[baselines.vla_cache]
similarity = 0.996
relevance = 0.5
strength = 1.0
start_fraction = 0.25
relevance_layer_fraction = 0.5
[baselines.bac]
updates = 3
bubbling = 1
branch = [ { name = "joint", cached = true, schedule = [] } ]
"#;

const TRI_BASELINES: &str = r#"
[baselines.bac]
updates = 5
bubbling = 0
branch = [ { name = "joint", cached = true, schedule = [
  [0, 2, 4, 6, 8], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9], [0, 5], [0, 2, 4, 6, 8], [0, 3, 6], [0, 1, 2, 3, 4, 5, 6, 7, 8, 9],
] } ]
"#;

fn profile(text: &str, extra: &str, mode: &str) -> Profile {
    let mut p = Profile::from_profile_toml(&format!("{text}\n{extra}")).unwrap();
    p.apply_override(&format!("mode={mode}")).unwrap();
    p
}

/// One DiT call as the model saw it.
#[derive(Clone, Debug)]
struct Call {
    stage: usize,
    inputs: Vec<Tensor>,
    outputs: Vec<Tensor>,
}

/// What a [`Spy`] saw, in order.
#[derive(Default)]
struct Seen {
    calls: Vec<Call>,
    /// Every readout (the whole chunk, before the engine picks the executed actions).
    chunks: Vec<Vec<f32>>,
    /// `block_rows` calls: (branch, layer, the input hidden state's stream).
    rows: Vec<(usize, usize, Tensor)>,
}

/// A model that forwards everything to `M` and records the calls.
struct Spy<M> {
    inner: M,
    seen: Arc<Mutex<Seen>>,
}

impl<M: WamModel> Spy<M> {
    fn new(inner: M) -> (Self, Arc<Mutex<Seen>>) {
        let seen = Arc::new(Mutex::new(Seen::default()));
        (Self { inner, seen: seen.clone() }, seen)
    }
}

impl<M: WamModel> WamModel for Spy<M> {
    type Condition = M::Condition;
    type StepCtx = M::StepCtx;

    fn spec(&self) -> &ModelSpec {
        self.inner.spec()
    }
    fn condition(&self, o: &Observation) -> ModelResult<M::Condition> {
        self.inner.condition(o)
    }
    fn solver(&self, b: usize, k: usize, c: &M::Condition) -> ModelResult<Box<dyn Solver>> {
        self.inner.solver(b, k, c)
    }
    fn prepare_branch(&self, b: usize, c: &mut M::Condition, earlier: &[BranchSample]) -> ModelResult<()> {
        self.inner.prepare_branch(b, c, earlier)
    }
    fn embed(&self, b: usize, input: &StepInput, c: &M::Condition) -> ModelResult<(Hidden, M::StepCtx)> {
        self.inner.embed(b, input, c)
    }
    fn blocks(&self, b: usize, h: Hidden, l: Range<usize>, x: &M::StepCtx, c: &M::Condition) -> ModelResult<Hidden> {
        self.inner.blocks(b, h, l, x, c)
    }
    fn output(
        &self,
        b: usize,
        h: Hidden,
        x: &M::StepCtx,
        input: &StepInput,
        c: &M::Condition,
    ) -> ModelResult<Vec<Tensor>> {
        let outputs = self.inner.output(b, h, x, input, c)?;
        let call = Call {
            stage: input.stage,
            inputs: input.tracks.iter().map(|t| t.latent.detach()).collect(),
            outputs: outputs.iter().map(|t| t.detach()).collect(),
        };
        self.seen.lock().unwrap().calls.push(call);
        Ok(outputs)
    }
    fn readout(&self, samples: &[BranchSample], c: &M::Condition) -> ModelResult<Tensor> {
        let chunk = self.inner.readout(samples, c)?;
        self.seen.lock().unwrap().chunks.push(chunk.flatten_all()?.to_vec1::<f32>()?);
        Ok(chunk)
    }
    fn action_track(&self) -> Option<(usize, usize)> {
        self.inner.action_track()
    }
    fn action_rows(&self, x0: &Tensor) -> ModelResult<Tensor> {
        self.inner.action_rows(x0)
    }
    fn with_action_rows(&self, latent: &Tensor, rows: &Tensor) -> ModelResult<Tensor> {
        self.inner.with_action_rows(latent, rows)
    }
    fn token_map(&self, b: usize) -> Option<TokenMap> {
        self.inner.token_map(b)
    }
    fn block_rows(
        &self,
        b: usize,
        h: Hidden,
        layer: usize,
        stream: Stream,
        active: &Tensor,
        x: &M::StepCtx,
        c: &M::Condition,
    ) -> ModelResult<Hidden> {
        self.seen.lock().unwrap().rows.push((b, layer, h.get(stream)?.clone()));
        self.inner.block_rows(b, h, layer, stream, active, x, c)
    }
}

fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
}

fn episode<M: WamModel>(model: M, p: Profile, horizon: usize) -> (EpisodeReport, Vec<Vec<f32>>) {
    let engine = Engine::new(model, p).unwrap();
    let mut env = env_for(engine.model().spec(), horizon);
    let cfg = EpisodeConfig { forecast: Forecast::Model, ..config(Execution::Synchronous) };
    let (_, report) = Episode::run(engine, &mut env, cfg).unwrap();
    (report, env.executed)
}

/// RTI-DP: a later replan enters the clean call with the previous sample's chunk advanced by
/// one action (no noise), its sample is relaxed towards that warm start, and one action is
/// executed per replan.
#[test]
fn rti_dp_warm_starts_from_the_advanced_solution_and_executes_one_action() {
    let (model, seen) = Spy::new(Joint::new(5));
    let joint = Joint::new(5);
    let (report, executed) = episode(model, profile(JOINT_PROFILE, JOINT_BASELINES, "rti_dp"), 5);
    assert!(executed.iter().all(|a| a.len() == 4), "one 4-D action per replan: {executed:?}");
    let seen = seen.lock().unwrap();
    // first replan native (5 calls), then one call per replan at the clean stage
    let stages: Vec<usize> = seen.calls.iter().map(|c| c.stage).collect();
    assert_eq!(stages, vec![0, 1, 2, 3, 4, 4, 4, 4, 4]);
    assert_eq!(report.records.iter().map(|r| r.layer_evals).collect::<Vec<_>>(), vec![40, 8, 8, 8, 8]);
    // the sample of replan t: its clean call's x0, relaxed towards its warm start from t = 1 on
    let mut sample = seen.calls[4].outputs[0].clone();
    for call in &seen.calls[5..] {
        let rows = advance_rows(&joint.action_rows(&sample).unwrap(), 1).unwrap();
        let warm = joint.with_action_rows(&sample, &rows).unwrap();
        assert!(close(&values(&call.inputs[0]), &values(&warm), 1e-6), "the warm start enters the clean call");
        sample = relax(&warm, &call.outputs[0], 0.8).unwrap();
    }
    // what was executed is the first action of each planned chunk
    for (a, chunk) in executed.iter().zip(&seen.chunks) {
        assert_eq!(a[..], chunk[..4]);
    }
}

/// RTC: the `d` actions executed while a replan runs are the previous chunk's, advanced by the
/// `s` executed before it; the new chunk fills the rest of the `s`; the VJP is timed beside the
/// DiT clock.
#[test]
fn rtc_executes_the_frozen_prefix_then_the_new_chunk() {
    let (model, seen) = Spy::new(Joint::new(5));
    let (report, executed) = episode(model, profile(JOINT_PROFILE, JOINT_BASELINES, "rtc"), 5);
    let seen = seen.lock().unwrap();
    let (d, s, dim) = (1, 2, 4);
    let chunks = &seen.chunks;
    assert_eq!(executed[0][..], chunks[0][..s * dim], "the first replan executes its own first s");
    for t in 1..executed.len() {
        let want: Vec<f32> = [&chunks[t - 1][s * dim..(s + d) * dim], &chunks[t][d * dim..s * dim]].concat();
        assert_eq!(executed[t], want, "replan {t}");
    }
    // guided replans call the DiT natively, with a VJP per step outside the DiT clock
    assert!(report.records[1..].iter().all(|r| r.vjp_ms > 0.0 && r.layer_evals == 40));
    assert_eq!(report.records[0].vjp_ms, 0.0);
}

/// RTC's guidance direction `(∂a/∂x)ᵀ W (Y − a)` is minus the gradient of
/// `E = ½ Σ W ‖Y − a(x)‖²`: checked against central differences through the Cosmos-like model
/// (every element: zero off the action frames, whose tokens the per-token layers keep apart).
#[test]
fn rtc_guidance_direction_matches_a_finite_difference() {
    let joint = Joint::new(5);
    let obs = Observation::new(0)
        .with("image", Tensor::new(&[[0.3f32; 8], [-0.2; 8]], &Device::Cpu).unwrap())
        .with("state", Tensor::new(&[0.1f32; 8], &Device::Cpu).unwrap());
    let cond = joint.condition(&obs).unwrap();
    let sigma = 9.61825;
    let forward = |x: &Tensor| -> Tensor {
        let input = StepInput { stage: 3, tracks: vec![TrackInput { latent: x.clone(), sigma, time: 0.0 }] };
        let (h, ctx) = joint.embed(0, &input, &cond).unwrap();
        let h = joint.blocks(0, h, 0..8, &ctx, &cond).unwrap();
        let x0 = joint.output(0, h, &ctx, &input, &cond).unwrap().remove(0);
        joint.action_rows(&x0).unwrap()
    };
    let x0 =
        wamachine_solver::SeededNoise::new(7).standard_normal(&[6, 8], &Device::Cpu).unwrap().affine(3.0, 0.0).unwrap();
    let target = Tensor::new(&[[0.5f32, -0.5, 0.25, 0.0]; 4], &Device::Cpu).unwrap();
    let weights = Tensor::new(&[[1f32], [1.0], [0.4], [0.0]], &Device::Cpu).unwrap();
    let x = Var::from_tensor(&x0).unwrap();
    let a = forward(x.as_tensor());
    let g = values(&guidance_direction(&x, &a, &target, &weights).unwrap());
    let energy = |x: &Tensor| -> f64 {
        let e = (&target - forward(x)).unwrap().sqr().unwrap().broadcast_mul(&weights).unwrap();
        0.5 * f64::from(e.sum_all().unwrap().to_scalar::<f32>().unwrap())
    };
    let h = 1e-2;
    let mut checked = 0;
    for i in 0..48 {
        let mut bump = vec![0f32; 48];
        bump[i] = h as f32;
        let delta = Tensor::from_vec(bump, (6, 8), &Device::Cpu).unwrap();
        let fd = (energy(&(&x0 + &delta).unwrap()) - energy(&(&x0 - &delta).unwrap())) / (2.0 * h);
        let tol = 1e-3 + 1e-2 * fd.abs();
        assert!((f64::from(g[i]) + fd).abs() <= tol, "element {i}: g {} vs −∂E/∂x {}", g[i], -fd);
        checked += usize::from(fd.abs() > 1e-3);
    }
    assert!(checked > 3, "the check saw non-zero gradients");
}

/// An observation source whose image keeps row 0 and changes row 1 every replan.
struct HalfStatic {
    step: usize,
}

impl HalfStatic {
    fn observation(&self) -> Observation {
        let changing: Vec<f32> = (0..8).map(|j| ((j + 3 * self.step) as f32).sin()).collect();
        let image = [vec![0.5f32; 8], changing].concat();
        Observation::new(self.step as u64)
            .with("image", Tensor::from_vec(image, (2, 8), &Device::Cpu).unwrap())
            .with("state", Tensor::new(&[0.2f32; 8], &Device::Cpu).unwrap())
    }
}

impl ObservationSource for HalfStatic {
    fn reset(&mut self, _: u64) -> Result<Observation> {
        self.step = 0;
        Ok(self.observation())
    }
    fn forecast(&mut self, _: &ActionChunk) -> Option<Observation> {
        None
    }
    fn execute(&mut self, _: &ActionChunk) -> Result<SourceStep> {
        self.step += 1;
        if self.step == 4 {
            return Ok(SourceStep::Done { success: None });
        }
        Ok(SourceStep::Next(self.observation()))
    }
}

/// VLA-Cache: the static token (image row 0) is reused in every layer from the start layer
/// on: its hidden state entering each later layer is the one of the previous replan at the
/// same stage and layer; the changed token is computed.
#[test]
fn vla_cache_reuses_the_static_token_from_the_previous_replan() {
    let (model, seen) = Spy::new(Joint::new(5));
    let engine = Engine::new(model, profile(JOINT_PROFILE, JOINT_BASELINES, "vla_cache")).unwrap();
    let cfg = EpisodeConfig { forecast: Forecast::Model, ..config(Execution::Synchronous) };
    let (_, report) = Episode::run(engine, &mut HalfStatic { step: 0 }, cfg).unwrap();
    // start layer ⌊0.25·8⌋ = 2: layers 2..8 with one of six tokens reused, 5 steps a replan
    let recs = &report.records;
    assert_eq!(recs[0].branches[0].reused_token_layers, 0);
    for r in &recs[1..] {
        assert_eq!((r.branches[0].reused_token_layers, r.branches[0].token_layers), (5 * 6, 5 * 6 * 6));
    }
    let seen = seen.lock().unwrap();
    // block_rows runs from the second replan on: 5 stages × 6 layers per replan
    assert_eq!(seen.rows.len(), 3 * 30);
    let row = |t: &Tensor, r: usize| values(&t.narrow(0, r, 1).unwrap());
    for replan in 1..3 {
        for i in 0..30 {
            let (_, layer, now) = &seen.rows[(replan - 1) * 30 + i + 30];
            let (_, _, before) = &seen.rows[(replan - 1) * 30 + i];
            if *layer > 2 {
                assert_eq!(
                    row(now, 0),
                    row(before, 0),
                    "replan {} layer {layer}: the static row is cached",
                    replan + 1
                );
            }
        }
    }
    // the changed row is not
    let (_, _, a) = &seen.rows[3];
    let (_, _, b) = &seen.rows[33];
    assert_ne!(row(a, 1), row(b, 1));
}

/// BAC: a layer is evaluated at the stages of its update set only; the counts are the table's
/// (Motus-like model: 6 layer groups, 10 steps, 37 updates of 60).
#[test]
fn bac_evaluates_the_scheduled_layers_only() {
    let p = profile(TRI_PROFILE, TRI_BASELINES, "bac");
    let bac = p.baselines.bac.clone().unwrap();
    let table = update_table(&bac.branch[0], 6, 10, bac.updates);
    let computed: usize = table.iter().flatten().filter(|u| **u).count();
    assert_eq!(computed, 5 + 10 + 2 + 5 + 3 + 10);
    let (report, _) = episode(TriStream::new(4), p, 4);
    for r in &report.records {
        let c = &r.branches[0];
        assert_eq!((c.dense_layers, c.skipped_layers, r.layer_evals), (60, 60 - computed, computed));
    }
    // the uniform fallback: k stages per layer (Cosmos-like: 3 of 5 in each of 8 layers)
    let (report, _) = episode(Joint::new(5), profile(JOINT_PROFILE, JOINT_BASELINES, "bac"), 3);
    assert!(report.records.iter().all(|r| r.layer_evals == 8 * 3));
}

/// BAC's calibration replan records every layer's residual at every step; its schedule has k
/// updates per layer, step 0 first, extended by the Bubbling Union.
#[test]
fn bac_calibration_gives_a_valid_schedule() {
    let p = profile(TRI_PROFILE, TRI_BASELINES, "native");
    let mut engine = Engine::new(TriStream::new(4), p).unwrap();
    let mut env = env_for(engine.model().spec(), 4);
    let mut calibration = Calibration::default();
    engine.begin_episode(0, 11);
    let mut obs = env.reset(0).unwrap();
    for replan in 0..3 {
        let (chunk, residuals) = engine.calibrate_bac(&obs, replan).unwrap();
        assert_eq!((residuals.len(), residuals[0].len(), residuals[0][0].len()), (1, 6, 10));
        calibration.add(&residuals[0]);
        match env.execute(&chunk).unwrap() {
            SourceStep::Next(o) => obs = o,
            SourceStep::Done { .. } => break,
        }
    }
    let plain = calibration.schedule(3, 0);
    assert!(plain.iter().all(|s| s.len() == 3 && s[0] == 0 && s.windows(2).all(|w| w[0] < w[1])), "{plain:?}");
    let bubbled = calibration.schedule(3, 2);
    let grown: Vec<usize> = (0..6).filter(|&l| bubbled[l] != plain[l]).collect();
    assert!(grown.len() <= 2 && bubbled.iter().zip(&plain).all(|(b, p)| p.iter().all(|s| b.contains(s))));
}
