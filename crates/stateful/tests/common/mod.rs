//! Synthetic models for the engine tests, shaped like the three real ones:
//!
//! - [`Joint`] (Cosmos-like): one branch, one `Joint` stream, a joint latent whose first two
//!   frames are conditioning frames, a rectified-flow-in-σ denoiser producing x0, the real
//!   `ResMultistep` solver (Karras, 5 stages, RES 2ab history);
//! - [`TwoBranch`] (Fast-WAM-like): a video branch (frame 0 reset to the observation by the
//!   post-step hook) then an action branch whose condition holds a "prefill" of the final video
//!   computed by `prepare_branch`; shifted flow Euler, 10 stages each;
//! - [`TriStream`] (Motus-like): one branch with video, action and und streams coupled in every
//!   layer, two tracks (video with frame-0 reset, actions) advanced by each joint call; linspace
//!   flow Euler, 10 stages.
//!
//! Layers are small residual maps `h + 0.25·tanh(h·W + coupling)` with seeded random weights.
//! Each model also has a plain native sampler ([`native_actions`]) written without the engine:
//! full forwards, the solver from stage 0, the noise of the (episode, replan) generator.
#![allow(dead_code)]

use std::ops::Range;

use candle_core::{DType, Device, Tensor};
use wamachine_core::{Hidden, Stream};
use wamachine_solver::{FlowConfig, FlowEuler, KarrasConfig, ResMultistep, SeededNoise, Solver};
use wamachine_stateful::*;

pub const D: usize = 16;

fn randn(seed: u64, shape: &[usize], scale: f64) -> Tensor {
    SeededNoise::new(seed).standard_normal(shape, &Device::Cpu).unwrap().affine(scale, 0.0).unwrap()
}

/// `x·W` with W `[in, out]`.
#[derive(Clone)]
struct Lin {
    w: Tensor,
    b: Tensor,
}

impl Lin {
    fn new(seed: u64, i: usize, o: usize, scale: f64) -> Self {
        Self { w: randn(seed, &[i, o], scale / (i as f64).sqrt()), b: randn(seed + 1, &[o], 0.1) }
    }
    fn fwd(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.matmul(&self.w)?.broadcast_add(&self.b)
    }
}

/// A sinusoidal time embedding `[D]`.
fn time_emb(t: f64) -> Tensor {
    let v: Vec<f32> = (0..D).map(|i| ((t * (1.0 + i as f64) * 0.7).sin() * 0.5) as f32).collect();
    Tensor::new(v, &Device::Cpu).unwrap()
}

/// One residual layer of a stream: `h + 0.25·tanh(h·W + c)` (c broadcast over tokens).
fn layer(h: &Tensor, w: &Lin, c: &Tensor) -> candle_core::Result<Tensor> {
    let u = w.fwd(h)?.broadcast_add(c)?.tanh()?;
    h + u.affine(0.25, 0.0)?
}

/// Optional one-shot NaN in the model output (the model itself misbehaving).
#[derive(Clone, Default)]
pub struct NanAt {
    pub call: Option<usize>,
    calls: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl NanAt {
    pub fn at(call: usize) -> Self {
        Self { call: Some(call), calls: Default::default() }
    }
    fn poison(&self, t: Tensor) -> candle_core::Result<Tensor> {
        let n = self.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        if Some(n) == self.call {
            Tensor::full(f32::NAN, t.shape(), t.device())?.to_dtype(t.dtype())
        } else {
            Ok(t)
        }
    }
}

fn m<T>(r: candle_core::Result<T>) -> ModelResult<T> {
    r.map_err(ModelError::from)
}

// ------------------------------------------------------------------------------------ Joint

/// Cosmos-like: latent `[6 frames, 8]`, frames 0–1 conditioning (the observation's `image`),
/// frames 2–5 generated; actions = tanh of frames 2–3 as `[4, 4]`.
pub struct Joint {
    spec: ModelSpec,
    inp: Lin,
    state: Lin,
    layers: Vec<Lin>,
    out: Lin,
    pub nan: NanAt,
}

pub struct JointCond {
    g: Tensor,
    mask: Tensor,
    ctx: Tensor,
}

pub const JOINT_PROFILE: &str = r#"
[mechanisms]
tr = true
or = true
rr = true
[rr]
gamma_cos = 0.9
gamma_fit = 0.4
[or]
tau = 0.12
kappa_max = 3
component = [ { name = "state", weight = 0.5 }, { name = "image", weight = 0.5 } ]
[[branch]]
name = "joint"
split = { q = 1, s = 3, e = 6, L = 8 }
stages = 5
entry_stage = 2
retain_stage = 3
steps = { first = 5, prefix = 1, rebound = 2, refresh = 3 }
rr_paths = ["first", "prefix", "refresh"]
track = [ { name = "joint", remap = true, shift = 0, scope = "2.." } ]
"#;

impl Joint {
    pub fn new(seed: u64) -> Self {
        let spec = ModelSpec {
            id: "toy-joint".into(),
            branches: vec![BranchSpec {
                name: "joint".into(),
                streams: vec![Stream::Joint],
                num_layers: 8,
                num_stages: 5,
                tracks: vec![TrackSpec::new("joint", [6, 8], 0)],
                prepare_layers: 0,
            }],
            observation: vec![FieldSpec::new("image", [2, 8]), FieldSpec::new("state", [8])],
            device: Device::Cpu,
        };
        Self {
            spec,
            inp: Lin::new(seed, 8, D, 1.0),
            state: Lin::new(seed + 10, 8, D, 0.5),
            layers: (0..8).map(|l| Lin::new(seed + 100 + 10 * l, D, D, 0.6)).collect(),
            out: Lin::new(seed + 1000, D, 8, 1.0),
            nan: NanAt::default(),
        }
    }
}

pub struct JointCtx {
    c: Tensor,
}

impl WamModel for Joint {
    type Condition = JointCond;
    type StepCtx = JointCtx;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, o: &Observation) -> ModelResult<JointCond> {
        let image = o.get("image")?;
        let g = Tensor::cat(&[image.clone(), Tensor::zeros((4, 8), DType::F32, &Device::Cpu)?], 0)?;
        let mask = Tensor::cat(
            &[Tensor::ones((2, 8), DType::F32, &Device::Cpu)?, Tensor::zeros((4, 8), DType::F32, &Device::Cpu)?],
            0,
        )?;
        let ctx = m(self.state.fwd(&o.get("state")?.unsqueeze(0)?))?;
        Ok(JointCond { g, mask, ctx })
    }

    fn solver(&self, _: usize, _: usize, _: &JointCond) -> ModelResult<Box<dyn Solver>> {
        Ok(Box::new(ResMultistep::new(KarrasConfig::cosmos_libero())?.with_finite_check(false)))
    }

    fn embed(&self, _: usize, input: &StepInput, cond: &JointCond) -> ModelResult<(Hidden, JointCtx)> {
        let tr = &input.tracks[0];
        let t = tr.sigma / (1.0 + tr.sigma);
        let x_in = (cond.mask.mul(&cond.g)? + (1.0 - &cond.mask)?.mul(&tr.latent.affine(1.0 - t, 0.0)?)?)?;
        let c = (time_emb(t).unsqueeze(0)? + &cond.ctx)?;
        let h = m(self.inp.fwd(&x_in))?.broadcast_add(&c)?;
        Ok((Hidden::single(Stream::Joint, h), JointCtx { c }))
    }

    fn blocks(&self, _: usize, h: Hidden, layers: Range<usize>, ctx: &JointCtx, _: &JointCond) -> ModelResult<Hidden> {
        let mut x = h.into_stream(Stream::Joint)?;
        for l in layers {
            x = m(layer(&x, &self.layers[l], &ctx.c))?;
        }
        Ok(Hidden::single(Stream::Joint, x))
    }

    fn output(
        &self,
        _: usize,
        h: Hidden,
        _: &JointCtx,
        input: &StepInput,
        cond: &JointCond,
    ) -> ModelResult<Vec<Tensor>> {
        let tr = &input.tracks[0];
        let t = tr.sigma / (1.0 + tr.sigma);
        let f = m(self.out.fwd(h.get(Stream::Joint)?))?;
        // x0 = c_skip·x + c_out·F, conditioning frames replaced.
        let x0 = (tr.latent.affine(1.0 - t, 0.0)? + f.affine(-t, 0.0)?)?;
        let x0 = (cond.mask.mul(&cond.g)? + (1.0 - &cond.mask)?.mul(&x0)?)?;
        Ok(vec![m(self.nan.poison(x0))?])
    }

    fn readout(&self, samples: &[BranchSample], _: &JointCond) -> ModelResult<Tensor> {
        Ok(samples[0].tracks[0].narrow(0, 2, 2)?.to_dtype(DType::F32)?.reshape((4, 4))?.tanh()?)
    }

    fn action_track(&self) -> Option<(usize, usize)> {
        Some((0, 0))
    }

    /// Frames 2–3 as the `[4, 4]` chunk (before the readout's tanh).
    fn action_rows(&self, x0: &Tensor) -> ModelResult<Tensor> {
        Ok(x0.narrow(0, 2, 2)?.reshape((4, 4))?)
    }

    fn with_action_rows(&self, latent: &Tensor, rows: &Tensor) -> ModelResult<Tensor> {
        let rows = rows.reshape((2, 8))?.to_dtype(latent.dtype())?;
        Ok(Tensor::cat(&[latent.narrow(0, 0, 2)?, rows, latent.narrow(0, 4, 2)?], 0)?)
    }

    /// The two conditioning frames are the image's two rows; the action frames query.
    fn token_map(&self, _: usize) -> Option<TokenMap> {
        let fields = vec![FieldTokens { field: "image".into(), grid: (2, 1), rows: vec![0, 1] }];
        Some(TokenMap { stream: Stream::Joint, fields, queries: vec![2, 3] })
    }
}

// ------------------------------------------------------------------------------------ TwoBranch

/// Fast-WAM-like: video `[4 frames, 6]` (frame 0 = the observation's `image`), then actions
/// `[12, 3]` conditioned on a prefill of the final video.
pub struct TwoBranch {
    spec: ModelSpec,
    v_in: Lin,
    v_layers: Vec<Lin>,
    v_out: Lin,
    a_in: Lin,
    a_layers: Vec<Lin>,
    a_out: Lin,
    state: Lin,
    prefill: Lin,
    pub nan: NanAt,
}

pub struct TwoCond {
    frame0: Tensor,
    ctx: Tensor,
    prefill: Option<Tensor>,
}

pub const TWO_PROFILE: &str = r#"
[rr]
gamma_cos = 0.9
gamma_fit = 0.4
[or]
tau = 0.12
kappa_max = 3
predicted_frame = "nearest"
component = [ { name = "image", weight = 1.0 }, { name = "state", weight = 1.0 } ]
[[branch]]
name = "video"
split = { q = 1, s = 2, e = 5, L = 6 }
stages = 10
entry_stage = 4
retain_stage = 5
steps = { first = 10, prefix = 2, rebound = 4, refresh = 6 }
rr_paths = ["first", "prefix", "refresh"]
track = [ { name = "video", remap = true, scope = "1.." } ]
[[branch]]
name = "action"
split = { q = 1, s = 2, e = 5, L = 6 }
stages = 10
entry_stage = 5
retain_stage = 5
steps = { first = 10, prefix = 0, rebound = 5, refresh = 5 }
rr_paths = ["first", "prefix", "refresh"]
track = [ { name = "action", remap = true, shift = 3 } ]
"#;

pub struct TwoCtx {
    c: Tensor,
}

impl TwoBranch {
    pub fn new(seed: u64) -> Self {
        let spec = ModelSpec {
            id: "toy-two".into(),
            branches: vec![
                BranchSpec {
                    name: "video".into(),
                    streams: vec![Stream::Video],
                    num_layers: 6,
                    num_stages: 10,
                    tracks: vec![TrackSpec::new("video", [4, 6], 0)],
                    prepare_layers: 0,
                },
                BranchSpec {
                    name: "action".into(),
                    streams: vec![Stream::Action],
                    num_layers: 6,
                    num_stages: 10,
                    tracks: vec![TrackSpec::new("action", [12, 3], 0)],
                    prepare_layers: 6,
                },
            ],
            observation: vec![FieldSpec::new("image", [1, 6]), FieldSpec::new("state", [5])],
            device: Device::Cpu,
        };
        Self {
            spec,
            v_in: Lin::new(seed, 6, D, 1.0),
            v_layers: (0..6).map(|l| Lin::new(seed + 100 + 10 * l, D, D, 0.6)).collect(),
            v_out: Lin::new(seed + 1000, D, 6, 1.0),
            a_in: Lin::new(seed + 2000, 3, D, 1.0),
            a_layers: (0..6).map(|l| Lin::new(seed + 2100 + 10 * l, D, D, 0.6)).collect(),
            a_out: Lin::new(seed + 3000, D, 3, 1.0),
            state: Lin::new(seed + 4000, 5, D, 0.5),
            prefill: Lin::new(seed + 5000, D, D, 0.5),
            nan: NanAt::default(),
        }
    }

    fn video_forward(&self, h: Tensor, layers: Range<usize>, c: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = h;
        for l in layers {
            x = layer(&x, &self.v_layers[l], c)?;
        }
        Ok(x)
    }
}

impl WamModel for TwoBranch {
    type Condition = TwoCond;
    type StepCtx = TwoCtx;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, o: &Observation) -> ModelResult<TwoCond> {
        Ok(TwoCond {
            frame0: o.get("image")?.clone(),
            ctx: m(self.state.fwd(&o.get("state")?.unsqueeze(0)?))?,
            prefill: None,
        })
    }

    fn solver(&self, branch: usize, _: usize, cond: &TwoCond) -> ModelResult<Box<dyn Solver>> {
        let s = FlowEuler::new(FlowConfig::fastwam())?.with_finite_check(false);
        Ok(if branch == 0 {
            let f0 = cond.frame0.clone();
            Box::new(s.with_post_step(move |x: Tensor, _: usize| {
                let rest = x.narrow(0, 1, x.dim(0)? - 1)?;
                Tensor::cat(&[f0.to_dtype(x.dtype())?, rest], 0)
            }))
        } else {
            Box::new(s)
        })
    }

    fn prepare_branch(&self, branch: usize, cond: &mut TwoCond, earlier: &[BranchSample]) -> ModelResult<()> {
        if branch == 1 {
            // "Prefill": the video DiT at t = 0 on the final video latent; its mean hidden state
            // becomes the action branch's context.
            let c = (time_emb(0.0).unsqueeze(0)? + &cond.ctx)?;
            let h = m(self.v_in.fwd(&earlier[0].tracks[0]))?.broadcast_add(&c)?;
            let h = m(self.video_forward(h, 0..6, &c))?;
            cond.prefill = Some(m(self.prefill.fwd(&h.mean_keepdim(0)?))?);
        }
        Ok(())
    }

    fn embed(&self, branch: usize, input: &StepInput, cond: &TwoCond) -> ModelResult<(Hidden, TwoCtx)> {
        let tr = &input.tracks[0];
        let te = time_emb(tr.time / 1000.0).unsqueeze(0)?;
        if branch == 0 {
            let c = (te + &cond.ctx)?;
            let h = m(self.v_in.fwd(&tr.latent))?.broadcast_add(&c)?;
            Ok((Hidden::single(Stream::Video, h), TwoCtx { c }))
        } else {
            let prefill = cond.prefill.as_ref().ok_or("action branch without prefill")?;
            let c = ((te + &cond.ctx)? + prefill)?;
            let h = m(self.a_in.fwd(&tr.latent))?.broadcast_add(&c)?;
            Ok((Hidden::single(Stream::Action, h), TwoCtx { c }))
        }
    }

    fn blocks(&self, branch: usize, h: Hidden, layers: Range<usize>, ctx: &TwoCtx, _: &TwoCond) -> ModelResult<Hidden> {
        if branch == 0 {
            let x = m(self.video_forward(h.into_stream(Stream::Video)?, layers, &ctx.c))?;
            Ok(Hidden::single(Stream::Video, x))
        } else {
            let mut x = h.into_stream(Stream::Action)?;
            for l in layers {
                x = m(layer(&x, &self.a_layers[l], &ctx.c))?;
            }
            Ok(Hidden::single(Stream::Action, x))
        }
    }

    fn output(&self, branch: usize, h: Hidden, _: &TwoCtx, _: &StepInput, _: &TwoCond) -> ModelResult<Vec<Tensor>> {
        let v =
            if branch == 0 { self.v_out.fwd(h.get(Stream::Video)?) } else { self.a_out.fwd(h.get(Stream::Action)?) };
        Ok(vec![m(self.nan.poison(m(v)?))?])
    }

    fn readout(&self, samples: &[BranchSample], _: &TwoCond) -> ModelResult<Tensor> {
        Ok(samples[1].tracks[0].to_dtype(DType::F32)?.tanh()?)
    }

    fn action_track(&self) -> Option<(usize, usize)> {
        Some((1, 0))
    }

    /// Video frame 0 is the image; the future frames query.
    fn token_map(&self, branch: usize) -> Option<TokenMap> {
        let fields = vec![FieldTokens { field: "image".into(), grid: (1, 1), rows: vec![0] }];
        (branch == 0).then(|| TokenMap { stream: Stream::Video, fields, queries: vec![1, 2, 3] })
    }
}

// ------------------------------------------------------------------------------------ TriStream

/// Motus-like: one joint branch, streams video `[3, D]`, action `[8, D]`, und `[4, D]`;
/// tracks video `[3 frames, 6]` (frame 0 reset) and action `[8, 4]`.
pub struct TriStream {
    spec: ModelSpec,
    v_in: Lin,
    a_in: Lin,
    u_in: Lin,
    layers: Vec<[Lin; 3]>,
    couple: Vec<[Lin; 3]>,
    v_out: Lin,
    a_out: Lin,
    pub nan: NanAt,
}

pub struct TriCond {
    frame0: Tensor,
    und: Tensor,
}

pub struct TriCtx {
    c: Tensor,
}

pub const TRI_PROFILE: &str = r#"
[rr]
gamma_cos = 0.9
gamma_fit = 0.4
[or]
tau = 0.12
kappa_max = 1
predicted_frame = "last"
component = [ { name = "image", weight = 1.0 }, { name = "state", weight = 1.0, floor = 1e-3 } ]
[[branch]]
name = "joint"
split = { q = 1, s = 3, e = 5, L = 6 }
stages = 10
entry_stage = 3
retain_stage = 3
steps = { first = 10, prefix = 3, rebound = 4, refresh = 7 }
rr_paths = ["prefix"]
track = [ { name = "video", remap = false, scope = "1.." }, { name = "action", remap = true } ]
"#;

impl TriStream {
    pub fn new(seed: u64) -> Self {
        let spec = ModelSpec {
            id: "toy-tri".into(),
            branches: vec![BranchSpec {
                name: "joint".into(),
                streams: vec![Stream::Video, Stream::Action, Stream::Und],
                num_layers: 6,
                num_stages: 10,
                tracks: vec![TrackSpec::new("video", [3, 6], 0), TrackSpec::new("action", [8, 4], 0)],
                prepare_layers: 0,
            }],
            observation: vec![FieldSpec::new("image", [1, 6]), FieldSpec::new("state", [4])],
            device: Device::Cpu,
        };
        let tri =
            |s: u64, scale: f64| [Lin::new(s, D, D, scale), Lin::new(s + 3, D, D, scale), Lin::new(s + 6, D, D, scale)];
        Self {
            spec,
            v_in: Lin::new(seed, 6, D, 1.0),
            a_in: Lin::new(seed + 10, 4, D, 1.0),
            u_in: Lin::new(seed + 20, 4, D, 1.0),
            layers: (0..6).map(|l| tri(seed + 100 + 20 * l, 0.6)).collect(),
            couple: (0..6).map(|l| tri(seed + 400 + 20 * l, 0.3)).collect(),
            v_out: Lin::new(seed + 1000, D, 6, 1.0),
            a_out: Lin::new(seed + 1100, D, 4, 1.0),
            nan: NanAt::default(),
        }
    }
}

impl WamModel for TriStream {
    type Condition = TriCond;
    type StepCtx = TriCtx;

    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn condition(&self, o: &Observation) -> ModelResult<TriCond> {
        let state = o.get("state")?;
        // Four und tokens from the state, scaled differently.
        let rows: Vec<Tensor> =
            (0..4).map(|i| state.affine(1.0 + 0.3 * i as f64, 0.1 * i as f64)).collect::<candle_core::Result<_>>()?;
        let und = m(self.u_in.fwd(&Tensor::stack(&rows, 0)?))?;
        Ok(TriCond { frame0: o.get("image")?.clone(), und })
    }

    fn solver(&self, _: usize, track: usize, cond: &TriCond) -> ModelResult<Box<dyn Solver>> {
        let s = FlowEuler::new(FlowConfig::motus())?.with_finite_check(false);
        Ok(if track == 0 {
            let f0 = cond.frame0.clone();
            Box::new(s.with_post_step(move |x: Tensor, _: usize| {
                let rest = x.narrow(0, 1, x.dim(0)? - 1)?;
                Tensor::cat(&[f0.to_dtype(x.dtype())?, rest], 0)
            }))
        } else {
            Box::new(s)
        })
    }

    fn embed(&self, _: usize, input: &StepInput, cond: &TriCond) -> ModelResult<(Hidden, TriCtx)> {
        let c = time_emb(input.tracks[0].time / 1000.0).unsqueeze(0)?;
        let v = m(self.v_in.fwd(&input.tracks[0].latent))?.broadcast_add(&c)?;
        let a = m(self.a_in.fwd(&input.tracks[1].latent))?.broadcast_add(&c)?;
        let h = Hidden::new(vec![(Stream::Video, v), (Stream::Action, a), (Stream::Und, cond.und.clone())])?;
        Ok((h, TriCtx { c }))
    }

    fn blocks(&self, _: usize, h: Hidden, layers: Range<usize>, ctx: &TriCtx, _: &TriCond) -> ModelResult<Hidden> {
        let mut s: Vec<Tensor> = h.iter().map(|(_, t)| t.clone()).collect();
        for l in layers {
            // Coupling: the mean token of all three streams, one map per stream.
            let all = Tensor::cat(&s, 0)?.mean_keepdim(0)?;
            let mut next = Vec::with_capacity(3);
            for (k, x) in s.iter().enumerate() {
                let c = (m(self.couple[l][k].fwd(&all))? + &ctx.c)?;
                next.push(m(layer(x, &self.layers[l][k], &c))?);
            }
            s = next;
        }
        Ok(Hidden::new(vec![
            (Stream::Video, s[0].clone()),
            (Stream::Action, s[1].clone()),
            (Stream::Und, s[2].clone()),
        ])?)
    }

    fn output(&self, _: usize, h: Hidden, _: &TriCtx, _: &StepInput, _: &TriCond) -> ModelResult<Vec<Tensor>> {
        let v = m(self.v_out.fwd(h.get(Stream::Video)?))?;
        let a = m(self.a_out.fwd(h.get(Stream::Action)?))?;
        Ok(vec![m(self.nan.poison(v))?, a])
    }

    fn readout(&self, samples: &[BranchSample], _: &TriCond) -> ModelResult<Tensor> {
        Ok(samples[0].tracks[1].to_dtype(DType::F32)?.tanh()?)
    }

    fn action_track(&self) -> Option<(usize, usize)> {
        Some((0, 1))
    }

    /// Video frame 0 is the image; the future frames query.
    fn token_map(&self, _: usize) -> Option<TokenMap> {
        let fields = vec![FieldTokens { field: "image".into(), grid: (1, 1), rows: vec![0] }];
        Some(TokenMap { stream: Stream::Video, fields, queries: vec![1, 2] })
    }
}

// ------------------------------------------------------------------------------------ native

/// The native replan of any model written without the engine: for each branch, `prepare`,
/// fresh noise `σ_0·ε` (ε from the replan's generator, tracks in order), full forwards from
/// stage 0 to the end, `sample`; then the readout.
pub fn native_actions<M: WamModel>(model: &M, obs: &Observation, seed: u64, episode: u64, replan: usize) -> Vec<f32> {
    let spec = model.spec();
    let mut cond = model.condition(obs).unwrap();
    let mut noise = wamachine_stateful::noise::replan_noise(seed, episode, replan);
    let eps: Vec<Vec<Tensor>> = spec
        .branches
        .iter()
        .map(|b| b.tracks.iter().map(|t| noise.standard_normal(t.shape.as_slice(), &Device::Cpu).unwrap()).collect())
        .collect();
    let mut samples = Vec::new();
    for (b, bs) in spec.branches.iter().enumerate() {
        model.prepare_branch(b, &mut cond, &samples).unwrap();
        let solvers: Vec<Box<dyn Solver>> = (0..bs.tracks.len()).map(|k| model.solver(b, k, &cond).unwrap()).collect();
        let mut states: Vec<_> = solvers
            .iter()
            .enumerate()
            .map(|(k, s)| s.start(&eps[b][k].affine(s.schedule().sigma(0).unwrap(), 0.0).unwrap(), 0).unwrap())
            .collect();
        while !solvers[0].is_done(&states[0]) {
            let stage = states[0].stage();
            let tracks = solvers
                .iter()
                .zip(&states)
                .map(|(s, st)| TrackInput {
                    latent: s.model_input(st).unwrap(),
                    sigma: s.schedule().sigma(stage).unwrap(),
                    time: s.schedule().time_input(stage).unwrap(),
                })
                .collect();
            let input = StepInput { stage, tracks };
            let (h, ctx) = model.embed(b, &input, &cond).unwrap();
            let h = model.blocks(b, h, 0..bs.num_layers, &ctx, &cond).unwrap();
            let outs = model.output(b, h, &ctx, &input, &cond).unwrap();
            states = solvers.iter().zip(&states).zip(&outs).map(|((s, st), o)| s.step(st, o).unwrap()).collect();
        }
        samples
            .push(BranchSample { tracks: solvers.iter().zip(&states).map(|(s, st)| s.sample(st).unwrap()).collect() });
    }
    model.readout(&samples, &cond).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

pub fn env_for(spec: &ModelSpec, horizon: usize) -> Recording<SyntheticEnv> {
    let mut cfg = SyntheticConfig::for_model(spec);
    cfg.horizon = horizon;
    Recording::new(SyntheticEnv::new(cfg))
}

pub fn config(execution: Execution) -> EpisodeConfig {
    EpisodeConfig {
        episode: 3,
        seed: 11,
        execution,
        forecast: Forecast::Source,
        compare_native: false,
        max_replans: usize::MAX,
    }
}
