//! The optimisation pieces every trainer of the task shares (candle autograd): the learning-rate
//! schedule, the weight initialisation by rule, AdamW with and without weight decay, global
//! gradient-norm clipping, the exponential moving average of the weights, the training loop
//! that drives them ([`optimize`]), the recipe every trainer declares ([`Recipe`], `recipe!`), a
//! model folder's training log ([`read_log`]), and a recipe's fields overridden from JSON (the
//! trainers' `--train` and size flags).

use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// The learning rate at `step` of `steps`: linear warm-up to `lr` over `warmup` steps, then a
/// cosine decay to `min_lr`: `lr_min + ½(lr − lr_min)(1 + cos(π·p))`, p the fraction after warm-up.
pub fn lr_at(lr: f64, min_lr: f64, warmup: usize, steps: usize, step: usize) -> f64 {
    if step < warmup {
        return lr * (step + 1) as f64 / warmup as f64;
    }
    let span = steps.saturating_sub(warmup).max(1) as f64;
    let p = ((step - warmup) as f64 / span).min(1.0);
    min_lr + 0.5 * (lr - min_lr) * (1.0 + (std::f64::consts::PI * p).cos())
}

/// The starting value of one variable.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    Ones,
    Zeros,
    /// `N(0, std²)` per element.
    Normal {
        std: f64,
    },
}

/// Sets every variable of `varmap` by `rule(name, dims)`, visiting the names in sorted order
/// (the draws depend only on `seed` and the key set).
pub fn initialize(varmap: &VarMap, seed: u64, rule: impl Fn(&str, &[usize]) -> Init) -> candle_core::Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n = var.elem_count();
        let values: Vec<f32> = match rule(name, &dims) {
            Init::Ones => vec![1.0; n],
            Init::Zeros => vec![0.0; n],
            Init::Normal { std } => (0..n).map(|_| (std * rng.sample::<f64, _>(StandardNormal)) as f32).collect(),
        };
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}

/// Variables seen as one flat vector `[Σ nᵢ]` (in the order given): an update of all of them is
/// a few large kernels, not a dozen small ones per variable.
pub struct Flat {
    vars: Vec<Var>,
}

impl Flat {
    pub fn new(vars: Vec<Var>) -> Self {
        Self { vars }
    }

    pub fn len(&self) -> usize {
        self.vars.iter().map(|v| v.elem_count()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.vars.is_empty()
    }

    /// The variables' values, flattened and concatenated (one variable's: a view of its storage).
    pub fn values(&self) -> candle_core::Result<Tensor> {
        self.concat(|v| Ok(v.as_tensor().detach()))
    }

    /// The variables' gradients in `grads`, a variable without one as zeros.
    pub fn gradients(&self, grads: &GradStore) -> candle_core::Result<Tensor> {
        self.concat(|v| match grads.get(v.as_tensor()) {
            Some(g) => Ok(g.clone()),
            None => v.as_tensor().zeros_like(),
        })
    }

    fn concat(&self, part: impl Fn(&Var) -> candle_core::Result<Tensor>) -> candle_core::Result<Tensor> {
        let parts = self.vars.iter().map(|v| part(v)?.flatten_all()).collect::<candle_core::Result<Vec<_>>>()?;
        Tensor::cat(&parts, 0)
    }

    /// Writes `flat` `[Σ nᵢ]` into the variables.
    pub fn store(&self, flat: &Tensor) -> candle_core::Result<()> {
        let mut offset = 0;
        for v in &self.vars {
            let n = v.elem_count();
            v.set(&flat.narrow(0, offset, n)?.reshape(v.shape())?)?;
            offset += n;
        }
        Ok(())
    }
}

/// AdamW (β = 0.9, 0.99; ε = 1e-8) over flat groups of variables, weight decay on the matrices
/// (rank ≥ 2) and none on the vectors (biases, norm weights, modulation tables of rank 1); with
/// bias corrections `m̂ = m/(1 − β₁ᵗ)`, `v̂ = v/(1 − β₂ᵗ)`:
/// `θ ← θ·(1 − lr·λ) − lr·m̂/(√v̂ + ε)`, candle_nn's `AdamW` op for op. A variable without a
/// gradient takes a zero one. The numbers that change from step to step come as a device
/// tensor ([`FlatAdamW::next_scalars`]) and the moments are updated in place, so that one
/// captured update replays every later one.
pub struct FlatAdamW {
    groups: Vec<AdamGroup>,
    step_t: i32,
}

struct AdamGroup {
    flat: Flat,
    weight_decay: f64,
    m: Tensor,
    v: Tensor,
}

impl FlatAdamW {
    const BETA1: f64 = 0.9;
    const BETA2: f64 = 0.99;
    const EPS: f64 = 1e-8;

    /// The optimizer of `vars`.
    pub fn new(vars: Vec<Var>, weight_decay: f64) -> candle_core::Result<Self> {
        let (matrices, vectors): (Vec<Var>, Vec<Var>) = vars.into_iter().partition(|v| v.rank() >= 2);
        let groups = [(matrices, weight_decay), (vectors, 0.0)]
            .into_iter()
            .filter(|(vars, _)| !vars.is_empty())
            .map(|(vars, weight_decay)| {
                let device = vars[0].device().clone();
                let flat = Flat::new(vars);
                let zeros = || Tensor::zeros(flat.len(), candle_core::DType::F32, &device);
                Ok(AdamGroup { m: zeros()?, v: zeros()?, flat, weight_decay })
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { groups, step_t: 0 })
    }

    /// The flat groups, in the order [`FlatAdamW::step`] returns their weights.
    pub fn groups(&self) -> impl Iterator<Item = &Flat> {
        self.groups.iter().map(|g| &g.flat)
    }

    /// How many numbers [`FlatAdamW::next_scalars`] returns.
    pub fn scalar_count(&self) -> usize {
        3 + self.groups.len()
    }

    /// Advances the step count t and returns that update's numbers at learning rate `lr`, in
    /// f32: `[1/(1 − β₁ᵗ), 1/(1 − β₂ᵗ), lr, then 1 − lr·λ of each group]` (computed in f64).
    pub fn next_scalars(&mut self, lr: f64) -> Vec<f32> {
        self.step_t += 1;
        let scale_m = 1.0 / (1.0 - Self::BETA1.powi(self.step_t));
        let scale_v = 1.0 / (1.0 - Self::BETA2.powi(self.step_t));
        let decays = self.groups.iter().map(|g| (1.0 - lr * g.weight_decay) as f32);
        [scale_m as f32, scale_v as f32, lr as f32].into_iter().chain(decays).collect()
    }

    /// One update from `grads` with the numbers `scalars` of [`FlatAdamW::next_scalars`]
    /// (`[scalar_count]` on the device), clipped to the global norm `grad_clip` (0: off):
    /// `g ← g · grad_clip / max(‖g‖, grad_clip)`, the factor in f64. The variables and moments
    /// change in place. Returns the norm before clipping (f64, on the device) and each group's
    /// new weights (flat).
    pub fn step(
        &mut self,
        grads: &GradStore,
        scalars: &Tensor,
        grad_clip: f64,
    ) -> candle_core::Result<(Tensor, Vec<Tensor>)> {
        let scalar = |i: usize| scalars.narrow(0, i, 1);
        if self.groups.is_empty() {
            return Ok((Tensor::new(0f64, scalars.device())?, Vec::new()));
        }
        let mut g: Vec<Tensor> =
            self.groups.iter().map(|group| group.flat.gradients(grads)).collect::<candle_core::Result<_>>()?;
        let squares = g.iter().map(|g| g.sqr()?.sum_all()).collect::<candle_core::Result<Vec<_>>>()?;
        let norm = Tensor::stack(&squares, 0)?.sum_all()?.to_dtype(candle_core::DType::F64)?.sqrt()?;
        if grad_clip > 0.0 {
            let clip = Tensor::new(grad_clip, norm.device())?;
            let factor = clip.broadcast_div(&norm.maximum(grad_clip)?)?.to_dtype(candle_core::DType::F32)?;
            g = g.iter().map(|g| g.broadcast_mul(&factor)).collect::<candle_core::Result<_>>()?;
        }
        let (scale_m, scale_v, lr) = (scalar(0)?, scalar(1)?, scalar(2)?);
        let mut weights = Vec::with_capacity(self.groups.len());
        for (k, (group, g)) in self.groups.iter_mut().zip(&g).enumerate() {
            let m = ((&group.m * Self::BETA1)? + (g * (1.0 - Self::BETA1))?)?;
            let v = ((&group.v * Self::BETA2)? + (g.sqr()? * (1.0 - Self::BETA2))?)?;
            let adjusted = (m.broadcast_mul(&scale_m)? / (v.broadcast_mul(&scale_v)?.sqrt()? + Self::EPS)?)?;
            let theta = (group.flat.values()?.broadcast_mul(&scalar(3 + k)?)? - adjusted.broadcast_mul(&lr)?)?;
            group.flat.store(&theta)?;
            group.m.slice_set(&m, 0, 0)?;
            group.v.slice_set(&v, 0, 0)?;
            weights.push(theta);
        }
        Ok((norm, weights))
    }
}

/// Exponential moving average of the optimizer's weights, `w̄ ← d·w̄ + (1 − d)·w` with the
/// warm-up `d = min(decay, (1 + n)/(10 + n))` at step n; `decay = 0` turns it off. The averages
/// change in place.
pub struct Ema {
    decay: f64,
    averages: Vec<Tensor>,
}

impl Ema {
    pub fn new(adam: &FlatAdamW, decay: f64) -> candle_core::Result<Self> {
        // a copy: the values of a one-variable group share that variable's storage
        let averages = adam.groups().map(|g| g.values()?.copy()).collect::<candle_core::Result<_>>()?;
        Ok(Self { decay, averages })
    }

    /// The numbers `[d, 1 − d]` of the update at step `step` (f64, rounded to f32).
    pub fn factors(&self, step: usize) -> [f32; 2] {
        let d = self.decay.min((1.0 + step as f64) / (10.0 + step as f64));
        [d as f32, (1.0 - d) as f32]
    }

    /// One update from the new weights `FlatAdamW::step` returned, with the numbers `factors`
    /// of [`Ema::factors`] (`[2]` on the device).
    pub fn update(&mut self, weights: &[Tensor], factors: &Tensor) -> candle_core::Result<()> {
        if self.decay <= 0.0 {
            return Ok(());
        }
        let (d, rest) = (factors.narrow(0, 0, 1)?, factors.narrow(0, 1, 1)?);
        for (avg, w) in self.averages.iter().zip(weights) {
            avg.slice_set(&(avg.broadcast_mul(&d)? + w.broadcast_mul(&rest)?)?, 0, 0)?;
        }
        Ok(())
    }

    /// Writes the averages into the optimizer's variables (the model then holds the EMA weights).
    pub fn store(&self, adam: &FlatAdamW) -> candle_core::Result<()> {
        if self.decay <= 0.0 {
            return Ok(());
        }
        adam.groups().zip(&self.averages).try_for_each(|(g, avg)| g.store(avg))
    }
}

/// The optimisation settings of a training loop (fields of every trainer's recipe).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Optimization {
    pub steps: usize,
    /// Peak learning rate, its warm-up steps and the end of its cosine decay ([`lr_at`]).
    pub lr: f64,
    pub min_lr: f64,
    pub warmup: usize,
    /// AdamW weight decay of the matrices.
    pub weight_decay: f64,
    /// Global gradient-norm clip (0: off).
    pub grad_clip: f64,
    /// Decay of the EMA of the weights ([`Ema`]; 0: off).
    pub ema_decay: f64,
    /// Steps per loss-curve point.
    pub log_every: usize,
    /// Stop after this long (measured from the trainer's start).
    pub max_seconds: Option<f64>,
}

/// A trainer's recipe, its `--train` object: the fields every recipe has ([`recipe!`]) and the
/// model's own.
pub trait Recipe: Clone + std::fmt::Debug + serde::Serialize + serde::de::DeserializeOwned {
    /// The loop's optimisation settings.
    fn optimization(&self) -> Optimization;
    /// Starts training from the weights file `weights` (the recipe's `init`).
    fn continue_from(&mut self, weights: &std::path::Path);
}

/// Declares a [`Recipe`]: the struct of the model's own fields (as written) amid the fields
/// every recipe has — the demonstration episodes, the batch, the optimisation of
/// [`Optimization`], the seed and the weights to start from — read from one flat JSON object
/// that refuses unknown fields.
macro_rules! recipe {
    ($(#[$meta:meta])* pub struct $name:ident { $($(#[$field_meta:meta])* pub $field:ident: $ty:ty,)* }) => {
        $(#[$meta])*
        #[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        pub struct $name {
            /// Demonstration episodes: train-split episodes `0..episodes`.
            pub episodes: u64,
            pub steps: usize,
            pub batch: usize,
            /// Peak learning rate (linear warm-up, then cosine decay to `min_lr`).
            pub lr: f64,
            pub min_lr: f64,
            pub warmup: usize,
            pub weight_decay: f64,
            /// Global gradient-norm clip.
            pub grad_clip: f64,
            $($(#[$field_meta])* pub $field: $ty,)*
            /// Seed of the initialisation, batch order, σ and ε draws.
            pub seed: u64,
            /// Steps between loss-curve points.
            pub log_every: usize,
            /// Decay of the exponential moving average of the weights (the saved weights); 0 = off.
            pub ema_decay: f64,
            /// Stop early (and say so in the report) once training has run this long.
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub max_seconds: Option<f64>,
            /// Start from these weights (a `weights.safetensors` of the same size) instead of the
            /// initialisation; the optimizer state starts fresh.
            #[serde(default, skip_serializing_if = "Option::is_none")]
            pub init: Option<String>,
        }

        impl $crate::training::Recipe for $name {
            fn optimization(&self) -> $crate::training::Optimization {
                $crate::training::Optimization {
                    steps: self.steps,
                    lr: self.lr,
                    min_lr: self.min_lr,
                    warmup: self.warmup,
                    weight_decay: self.weight_decay,
                    grad_clip: self.grad_clip,
                    ema_decay: self.ema_decay,
                    log_every: self.log_every,
                    max_seconds: self.max_seconds,
                }
            }

            fn continue_from(&mut self, weights: &std::path::Path) {
                self.init = Some(weights.display().to_string());
            }
        }
    };
}
pub(crate) use recipe;

/// One step's losses: `loss` is minimised, the `logged` scalars are averaged into the curve.
pub struct StepLosses<const N: usize> {
    pub loss: Tensor,
    pub logged: [Tensor; N],
}

/// One loss-curve point: the means of the logged scalars over the steps since the last point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CurvePoint<const N: usize> {
    /// Steps done.
    pub step: usize,
    pub means: [f64; N],
    /// The learning rate of the point's last step.
    pub lr: f64,
    /// Seconds since the trainer started.
    pub seconds: f64,
}

/// A training step's inputs on the device (the batch and its draws, everything that changes
/// from one step to the next): on CUDA a captured step reads them from buffers it owns
/// ([`GraphInput`](wamachine_core::graphs::GraphInput)); elsewhere any value.
#[cfg(feature = "cuda")]
pub trait StepInputs: wamachine_core::graphs::GraphInput {}
#[cfg(feature = "cuda")]
impl<T: wamachine_core::graphs::GraphInput> StepInputs for T {}
/// A training step's inputs on the device (on CUDA builds: buffers a captured step reads).
#[cfg(not(feature = "cuda"))]
pub trait StepInputs {}
#[cfg(not(feature = "cuda"))]
impl<T> StepInputs for T {}

/// How a training loop ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopEnd {
    /// Steps run (fewer than `steps` only when `max_seconds` stopped the loop).
    pub steps_done: usize,
    /// Mean seconds per step after the first (the first includes the lazy allocations and, on
    /// CUDA, the capture).
    pub seconds_per_step: f64,
    /// Whether the steps after the first replayed one captured CUDA graph.
    pub captured: bool,
}

/// The training loop over the variables of `varmap` but those named in `frozen` (buffers a
/// checkpoint stores, held fixed): step k takes the learning rate [`lr_at`]`(k)`, the inputs
/// of `inputs(k)` (uploaded to the device), the losses of `losses(inputs)`, one AdamW step on
/// `loss` (gradients clipped) and one EMA update; every `log_every` steps and at the last one a
/// [`CurvePoint`] goes to `on_point`; the loop stops early once `max_seconds` have passed since
/// `started`. At the end the variables hold the EMA weights.
///
/// On CUDA step 0 runs eagerly, then one step — forward, backward, update, EMA — is captured as
/// a CUDA graph that every later step replays after copying its inputs and numbers into the
/// graph's buffers: the same kernels without a host launch each. `losses` must then read the
/// device only through `inputs` (a host upload inside it fails the capture, and the loop goes
/// on eagerly, saying why). `TRAIN_EAGER=1` in the environment keeps every step eager;
/// `TRAIN_PROFILE` set too, and it prints each step's seconds of its phases, the device's work
/// included ([`StepProfile`]).
pub fn optimize<I: StepInputs, const N: usize, E: From<candle_core::Error> + std::fmt::Display>(
    varmap: &VarMap,
    frozen: &[&str],
    opt: &Optimization,
    started: Instant,
    mut inputs: impl FnMut(usize) -> Result<I, E>,
    mut losses: impl FnMut(&I) -> Result<StepLosses<N>, E>,
    mut on_point: impl FnMut(CurvePoint<N>),
) -> Result<LoopEnd, E> {
    // sorted by name: the flat order, and with it every sum over the variables, is the same in
    // every run
    let trainable: Vec<Var> = {
        let data = varmap.data().lock().expect("varmap lock");
        let mut named: Vec<(&String, &Var)> =
            data.iter().filter(|(name, _)| !frozen.contains(&name.as_str())).collect();
        named.sort_by_key(|(name, _)| *name);
        named.into_iter().map(|(_, v)| v.clone()).collect()
    };
    let device = trainable.first().map_or(Device::Cpu, |v| v.device().clone());
    let adam = FlatAdamW::new(trainable, opt.weight_decay)?;
    let ema = Ema::new(&adam, opt.ema_decay)?;
    let mut update = Update { adam, ema, grad_clip: opt.grad_clip };
    let mut profile = std::env::var_os("TRAIN_PROFILE").is_some().then(StepProfile::default);
    let eager = std::env::var("TRAIN_EAGER").is_ok_and(|v| v == "1");
    let mut runner = Runner::new(&device, profile.is_none() && !eager);
    let (mut sums, mut count, mut steps_done, mut after_first) = ([0f64; N], 0usize, 0, None);
    for step in 0..opt.steps {
        let lr = lr_at(opt.lr, opt.min_lr, opt.warmup, opt.steps, step);
        let x = inputs(step)?;
        let scalars = update.next_scalars(lr, step);
        let n = scalars.len();
        let scalars = Tensor::from_vec(scalars, n, &device)?;
        let mut laps = Laps::new(profile.is_some());
        let logged = runner.step(&device, &mut update, &mut losses, &x, &scalars, &mut laps)?;
        for (sum, x) in sums.iter_mut().zip(&logged) {
            *sum += x.to_scalar::<f32>()? as f64;
        }
        if step == 0 {
            runner.capture(&device, &mut update, &mut losses, &x, &scalars, &logged);
            after_first = Some(Instant::now());
        }
        steps_done = step + 1;
        if let Some(p) = profile.as_mut() {
            p.report(step, &laps.seconds);
        }
        count += 1;
        if steps_done % opt.log_every == 0 || steps_done == opt.steps {
            let means = sums.map(|s| s / count as f64);
            on_point(CurvePoint { step: steps_done, means, lr, seconds: started.elapsed().as_secs_f64() });
            (sums, count) = ([0.0; N], 0);
        }
        if opt.max_seconds.is_some_and(|m| started.elapsed().as_secs_f64() >= m) {
            break;
        }
    }
    update.ema.store(&update.adam)?;
    let seconds_per_step = match after_first {
        Some(t) if steps_done > 1 => t.elapsed().as_secs_f64() / (steps_done - 1) as f64,
        _ => started.elapsed().as_secs_f64(),
    };
    Ok(LoopEnd { steps_done, seconds_per_step, captured: runner.is_captured() })
}

/// A loop's optimizer state: AdamW, the EMA and the clip norm.
struct Update {
    adam: FlatAdamW,
    ema: Ema,
    grad_clip: f64,
}

impl Update {
    /// Step `step`'s numbers at learning rate `lr`: AdamW's ([`FlatAdamW::next_scalars`]), then
    /// the EMA's ([`Ema::factors`]).
    fn next_scalars(&mut self, lr: f64, step: usize) -> Vec<f32> {
        let mut s = self.adam.next_scalars(lr);
        s.extend(self.ema.factors(step));
        s
    }

    /// One step on the device: the losses of `inputs`, the backward, the AdamW update and the
    /// EMA with the step's `scalars`; returns the logged scalars (on the device).
    fn run<I, const N: usize, E: From<candle_core::Error>>(
        &mut self,
        losses: &mut impl FnMut(&I) -> Result<StepLosses<N>, E>,
        inputs: &I,
        scalars: &Tensor,
        laps: &mut Laps,
    ) -> Result<[Tensor; N], E> {
        let n = self.adam.scalar_count();
        let StepLosses { loss, logged } = losses(inputs)?;
        laps.lap(loss.device())?;
        let grads = loss.backward()?;
        laps.lap(loss.device())?;
        let (_, weights) = self.adam.step(&grads, &scalars.narrow(0, 0, n)?, self.grad_clip)?;
        laps.lap(loss.device())?;
        self.ema.update(&weights, &scalars.narrow(0, n, 2)?)?;
        laps.lap(loss.device())?;
        Ok(logged)
    }
}

/// How the loop runs its steps: eagerly, or, from step 1 on, as one captured CUDA graph.
struct Runner<I> {
    /// Capture the step after step 0.
    #[cfg(feature = "cuda")]
    capture: bool,
    #[cfg(feature = "cuda")]
    graph: Option<CapturedStep<I>>,
    inputs: std::marker::PhantomData<fn(&I)>,
}

impl<I: StepInputs> Runner<I> {
    #[cfg_attr(not(feature = "cuda"), allow(unused_variables))]
    fn new(device: &Device, capture: bool) -> Self {
        Self {
            #[cfg(feature = "cuda")]
            capture: capture && device.is_cuda(),
            #[cfg(feature = "cuda")]
            graph: None,
            inputs: std::marker::PhantomData,
        }
    }

    fn is_captured(&self) -> bool {
        #[cfg(feature = "cuda")]
        return self.graph.is_some();
        #[cfg(not(feature = "cuda"))]
        false
    }

    /// One step: the graph's replay, or [`Update::run`] with candle's small-upload cache on.
    fn step<const N: usize, E: From<candle_core::Error>>(
        &self,
        device: &Device,
        update: &mut Update,
        losses: &mut impl FnMut(&I) -> Result<StepLosses<N>, E>,
        inputs: &I,
        scalars: &Tensor,
        laps: &mut Laps,
    ) -> Result<Vec<Tensor>, E> {
        #[cfg(feature = "cuda")]
        if let Some(graph) = &self.graph {
            return Ok(graph.replay(inputs, scalars)?.to_vec());
        }
        let _cache = upload_cache(device)?;
        Ok(update.run(losses, inputs, scalars, laps)?.to_vec())
    }

    /// After the eager step 0 (its `inputs`, `scalars` and `logged` results): captures the
    /// step if wished; a failed capture is reported and the steps stay eager.
    #[cfg_attr(not(feature = "cuda"), allow(unused_variables))]
    fn capture<const N: usize, E: From<candle_core::Error> + std::fmt::Display>(
        &mut self,
        device: &Device,
        update: &mut Update,
        losses: &mut impl FnMut(&I) -> Result<StepLosses<N>, E>,
        inputs: &I,
        scalars: &Tensor,
        logged: &[Tensor],
    ) {
        #[cfg(feature = "cuda")]
        if std::mem::take(&mut self.capture) {
            match CapturedStep::capture(device, update, losses, inputs, scalars, logged) {
                Ok(graph) => {
                    eprintln!("training: steps 1.. replay one CUDA graph of the step");
                    self.graph = Some(graph);
                }
                Err(e) => {
                    eprintln!("training: the step could not be captured as a CUDA graph, the steps run eagerly: {e}")
                }
            }
        }
    }
}

/// candle's small-upload cache on this thread (CUDA): the dims and strides every strided op
/// uploads come from device copies, not from a pageable copy that waits for the stream to drain.
#[cfg(feature = "cuda")]
fn upload_cache(device: &Device) -> candle_core::Result<Option<wamachine_core::cuda::ParamCache>> {
    device.is_cuda().then(|| wamachine_core::cuda::param_cache(device)).transpose()
}

#[cfg(not(feature = "cuda"))]
fn upload_cache(_: &Device) -> candle_core::Result<Option<()>> {
    Ok(None)
}

/// One training step captured as a CUDA graph: its inputs and numbers live in buffers of its
/// own, which every replay reads after the new step's values are copied in; its outputs are the
/// logged scalars.
#[cfg(feature = "cuda")]
struct CapturedStep<I> {
    inputs: I,
    scalars: Tensor,
    graph: wamachine_core::cuda::GraphStep,
}

#[cfg(feature = "cuda")]
impl<I: StepInputs> CapturedStep<I> {
    /// Captures [`Update::run`] on buffers shaped like `inputs` and `scalars`, after the eager
    /// step that returned `logged`.
    fn capture<const N: usize, E: From<candle_core::Error> + std::fmt::Display>(
        device: &Device,
        update: &mut Update,
        losses: &mut impl FnMut(&I) -> Result<StepLosses<N>, E>,
        inputs: &I,
        scalars: &Tensor,
        logged: &[Tensor],
    ) -> candle_core::Result<Self> {
        let (inputs, scalars) = (inputs.deep_copy()?, wamachine_core::graphs::fresh(scalars)?);
        let graph = wamachine_core::cuda::GraphStep::capture_warmed(device, logged, || {
            let logged = update.run(losses, &inputs, &scalars, &mut Laps::new(false));
            Ok(logged.map_err(|e| candle_core::Error::Msg(e.to_string()))?.to_vec())
        })?;
        Ok(Self { inputs, scalars, graph })
    }

    /// Copies `inputs` and `scalars` into the buffers and launches the graph; returns its outputs.
    fn replay(&self, inputs: &I, scalars: &Tensor) -> candle_core::Result<&[Tensor]> {
        use wamachine_core::cuda::copy_into;
        for (buffer, x) in self.inputs.tensors().into_iter().zip(inputs.tensors()) {
            copy_into(buffer, x)?;
        }
        copy_into(&self.scalars, scalars)?;
        self.graph.replay()?;
        Ok(self.graph.outputs())
    }
}

/// Wall-clock laps of one step's phases; each lap waits for the device's queued work (only when
/// profiling: the waits cost the overlap of host and device).
struct Laps {
    enabled: bool,
    last: Instant,
    seconds: Vec<f64>,
}

impl Laps {
    fn new(enabled: bool) -> Self {
        Self { enabled, last: Instant::now(), seconds: Vec::new() }
    }

    fn lap(&mut self, device: &Device) -> candle_core::Result<()> {
        if self.enabled {
            device.synchronize()?;
            let now = Instant::now();
            self.seconds.push((now - self.last).as_secs_f64());
            self.last = now;
        }
        Ok(())
    }
}

/// `TRAIN_PROFILE`'s log: every step's phases, and their medians over steps 2.. every 10 steps.
#[derive(Default)]
struct StepProfile {
    phases: Vec<[f64; 4]>,
}

impl StepProfile {
    const NAMES: [&'static str; 4] = ["data + forward", "backward", "clip + AdamW", "EMA"];

    fn report(&mut self, step: usize, laps: &[f64]) {
        let phases: [f64; 4] = laps.try_into().expect("four laps");
        let line = |p: &[f64; 4]| {
            let parts: Vec<String> = Self::NAMES.iter().zip(p).map(|(n, s)| format!("{n} {s:.4} s")).collect();
            format!("{}; step {:.4} s", parts.join(", "), p.iter().sum::<f64>())
        };
        eprintln!("profile: step {step}: {}", line(&phases));
        if step >= 1 {
            self.phases.push(phases);
        }
        if !self.phases.is_empty() && self.phases.len().is_multiple_of(10) {
            let median = std::array::from_fn(|k| {
                let mut xs: Vec<f64> = self.phases.iter().map(|p| p[k]).collect();
                xs.sort_by(f64::total_cmp);
                xs[xs.len() / 2]
            });
            eprintln!("profile: median of {} steps: {}", self.phases.len(), line(&median));
        }
    }
}

/// The training log of a model folder, `DIR/train.json`: one report per run or stage, oldest
/// first (a continued run appends its report to its `init` folder's log).
pub fn read_log<R: serde::de::DeserializeOwned>(dir: &std::path::Path) -> Result<Vec<R>, String> {
    let path = dir.join("train.json");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: not a list of training reports: {e}", path.display()))
}

/// `base` with the fields of the JSON object `over` in place of its own (`None`: `base` as it
/// is); `T`'s deserializer refuses unknown fields and wrong types. `what` names the override
/// in the error.
pub fn with_json_overrides<T: serde::Serialize + serde::de::DeserializeOwned>(
    base: T,
    over: Option<&str>,
    what: &str,
) -> Result<T, String> {
    let mut fields = serde_json::to_value(base).map_err(|e| format!("{what}: {e}"))?;
    if let Some(over) = over {
        let over: serde_json::Value = serde_json::from_str(over).map_err(|e| format!("{what}: not JSON: {e}"))?;
        let over = over.as_object().ok_or_else(|| format!("{what}: must be a JSON object"))?;
        for (k, x) in over {
            fields[k] = x.clone();
        }
    }
    serde_json::from_value(fields).map_err(|e| format!("{what}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_up_then_cosine() {
        assert_eq!(lr_at(1.0, 0.1, 4, 14, 0), 0.25);
        assert_eq!(lr_at(1.0, 0.1, 4, 14, 3), 1.0);
        assert!((lr_at(1.0, 0.1, 4, 14, 4) - 1.0).abs() < 1e-12);
        assert!((lr_at(1.0, 0.1, 4, 14, 9) - 0.55).abs() < 1e-12);
        assert!((lr_at(1.0, 0.1, 4, 14, 14) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn flat_adamw_is_candles_adamw_on_every_variable() {
        // a matrix (decayed) and two vectors (not), three steps of fixed gradients, clipping off
        use candle_core::{DType, Device};
        use candle_nn::{AdamW, Optimizer, ParamsAdamW};
        let values = |n: usize, k: f32| (0..n).map(|i| ((i as f32 + k) * 0.37).sin()).collect::<Vec<f32>>();
        let make = || -> Vec<Var> {
            let shapes: [&[usize]; 3] = [&[3, 4], &[4], &[5]];
            shapes
                .iter()
                .enumerate()
                .map(|(i, &dims)| {
                    let t = Tensor::from_vec(values(dims.iter().product(), i as f32), dims, &Device::Cpu).unwrap();
                    Var::from_tensor(&t).unwrap()
                })
                .collect()
        };
        let (ours, theirs) = (make(), make());
        let (lr, wd) = (0.05, 0.1);
        let mut flat = FlatAdamW::new(ours.clone(), wd).unwrap();
        let params = |weight_decay| ParamsAdamW { lr, beta1: 0.9, beta2: 0.99, eps: 1e-8, weight_decay };
        let mut decayed = AdamW::new(vec![theirs[0].clone()], params(wd)).unwrap();
        let mut plain = AdamW::new(theirs[1..].to_vec(), params(0.0)).unwrap();
        for step in 0..3 {
            // loss Σ w ⊙ c: the gradient of each variable is c, different per step
            let loss = |vars: &[Var]| -> Tensor {
                let terms: Vec<Tensor> = vars
                    .iter()
                    .enumerate()
                    .map(|(i, v)| {
                        let c =
                            Tensor::from_vec(values(v.elem_count(), (10 * step + i) as f32), v.shape(), &Device::Cpu);
                        (v.as_tensor() * c.unwrap()).unwrap().sum_all().unwrap()
                    })
                    .collect();
                Tensor::stack(&terms, 0).unwrap().sum_all().unwrap()
            };
            let scalars = Tensor::new(flat.next_scalars(lr).as_slice(), &Device::Cpu).unwrap();
            flat.step(&loss(&ours).backward().unwrap(), &scalars, 0.0).unwrap();
            let grads = loss(&theirs).backward().unwrap();
            decayed.step(&grads).unwrap();
            plain.step(&grads).unwrap();
        }
        for (a, b) in ours.iter().zip(&theirs) {
            let (a, b) = (
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                b.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            );
            assert_eq!(a, b, "bit for bit");
        }
        assert_eq!(ours[0].dtype(), DType::F32);
    }

    #[test]
    fn clipping_scales_the_global_norm_and_the_ema_follows_the_weights() {
        let w = Var::from_tensor(&Tensor::new(&[3f32, 4.0], &candle_core::Device::Cpu).unwrap()).unwrap();
        let mut adam = FlatAdamW::new(vec![w.clone()], 0.0).unwrap();
        let mut ema = Ema::new(&adam, 0.5).unwrap();
        // loss ½‖w‖²: gradient w, norm 5
        let grads = (w.as_tensor().sqr().unwrap().sum_all().unwrap() * 0.5).unwrap().backward().unwrap();
        let scalars = Tensor::new(adam.next_scalars(0.1).as_slice(), w.device()).unwrap();
        let (norm, weights) = adam.step(&grads, &scalars, 1.0).unwrap();
        let norm = norm.to_scalar::<f64>().unwrap();
        assert!((norm - 5.0).abs() < 1e-6, "{norm}");
        // Adam's first step moves every coordinate by lr (the clipped gradient's sign)
        let after = w.as_tensor().to_vec1::<f32>().unwrap();
        assert!((after[0] - 2.9).abs() < 1e-5 && (after[1] - 3.9).abs() < 1e-5, "{after:?}");
        ema.update(&weights, &Tensor::new(&ema.factors(0), w.device()).unwrap()).unwrap();
        ema.store(&adam).unwrap();
        // d = min(0.5, 1/10) at step 0: w̄ = 0.1·(3, 4) + 0.9·(2.9, 3.9)
        let avg = w.as_tensor().to_vec1::<f32>().unwrap();
        assert!((avg[0] - 2.91).abs() < 1e-5 && (avg[1] - 3.91).abs() < 1e-5, "{avg:?}");
    }

    #[test]
    fn the_loop_logs_every_log_every_steps_and_stops_on_time() {
        // minimise (w − 3)² from w = 0: a point at steps 2, 4 and the last (5), each the mean
        // of its steps' logged (w − 3)²
        let varmap = VarMap::new();
        let w = varmap
            .get(1, "w", candle_nn::Init::Const(0.0), candle_core::DType::F32, &candle_core::Device::Cpu)
            .unwrap();
        let opt = Optimization {
            steps: 5,
            lr: 0.1,
            min_lr: 0.1,
            warmup: 0,
            weight_decay: 0.0,
            grad_clip: 0.0,
            ema_decay: 0.0,
            log_every: 2,
            max_seconds: None,
        };
        let (mut seen, mut points) = (Vec::new(), Vec::new());
        // the step's input: the target 3
        let target = |_: usize| Tensor::new(&[3f32], &candle_core::Device::Cpu);
        let losses = |t: &Tensor| -> candle_core::Result<StepLosses<1>> {
            let loss = w.broadcast_sub(t)?.sqr()?.sum_all()?;
            Ok(StepLosses { loss: loss.clone(), logged: [loss] })
        };
        let mut record = |l: &StepLosses<1>| seen.push(l.loss.to_scalar::<f32>().unwrap() as f64);
        let end = optimize(
            &varmap,
            &[],
            &opt,
            Instant::now(),
            target,
            |t| {
                let l = losses(t)?;
                record(&l);
                Ok::<_, candle_core::Error>(l)
            },
            |p| points.push(p),
        )
        .unwrap();
        assert!(!end.captured);
        assert_eq!(end.steps_done, 5);
        assert_eq!(points.iter().map(|p| p.step).collect::<Vec<_>>(), [2, 4, 5]);
        let mean = |a: &[f64]| a.iter().sum::<f64>() / a.len() as f64;
        for (p, want) in points.iter().zip([mean(&seen[0..2]), mean(&seen[2..4]), seen[4]]) {
            assert!((p.means[0] - want).abs() < 1e-9, "{p:?}: {want}");
        }
        assert!(seen.windows(2).all(|x| x[1] < x[0]), "the loss falls: {seen:?}");
        // a spent time budget stops the loop after its first step
        let started = Instant::now() - std::time::Duration::from_secs(10);
        let end =
            optimize(&varmap, &[], &Optimization { max_seconds: Some(1.0), ..opt }, started, target, losses, |_| ())
                .unwrap();
        assert_eq!(end.steps_done, 1);
    }

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Fields {
        steps: usize,
        lr: f64,
    }

    #[test]
    fn json_overrides_replace_named_fields_and_refuse_bad_ones() {
        let base = || Fields { steps: 10, lr: 0.5 };
        assert_eq!(with_json_overrides(base(), None, "--train"), Ok(base()));
        assert_eq!(with_json_overrides(base(), Some(r#"{"steps": 3}"#), "--train"), Ok(Fields { steps: 3, lr: 0.5 }));
        for bad in [r#"{"step": 3}"#, r#"{"steps": "3"}"#, "[1]", "{"] {
            let e = with_json_overrides(base(), Some(bad), "--train").unwrap_err();
            assert!(e.starts_with("--train: "), "{bad}: {e}");
        }
    }

    recipe! {
        /// A recipe with a field of its own.
        pub struct Shifted {
            /// The model's own field.
            pub shift: f64,
        }
    }

    #[test]
    fn a_recipe_is_one_flat_object_of_the_shared_and_its_own_fields() {
        let recipe = Shifted {
            episodes: 4,
            steps: 10,
            batch: 2,
            lr: 0.5,
            min_lr: 0.1,
            warmup: 1,
            weight_decay: 0.01,
            grad_clip: 1.0,
            shift: 3.0,
            seed: 7,
            log_every: 5,
            ema_decay: 0.9,
            max_seconds: None,
            init: None,
        };
        let json = r#"{"episodes":4,"steps":10,"batch":2,"lr":0.5,"min_lr":0.1,"warmup":1,"weight_decay":0.01,"grad_clip":1.0,"shift":3.0,"seed":7,"log_every":5,"ema_decay":0.9}"#;
        assert_eq!(serde_json::to_string(&recipe).unwrap(), json);
        let want = Optimization {
            steps: 10,
            lr: 0.5,
            min_lr: 0.1,
            warmup: 1,
            weight_decay: 0.01,
            grad_clip: 1.0,
            ema_decay: 0.9,
            log_every: 5,
            max_seconds: None,
        };
        assert_eq!(recipe.optimization(), want);
        let mut continued = with_json_overrides(recipe, Some(r#"{"shift": 2, "max_seconds": 60}"#), "--train").unwrap();
        assert_eq!((continued.shift, continued.optimization().max_seconds), (2.0, Some(60.0)));
        continued.continue_from(std::path::Path::new("prev/weights.safetensors"));
        assert_eq!(continued.init.as_deref(), Some("prev/weights.safetensors"));
    }

    #[test]
    fn every_trainers_recipe_refuses_an_unknown_field_by_name() {
        fn refused<R: Recipe>(recipe: R, own: &str) {
            let e = with_json_overrides(recipe, Some(r#"{"step": 3}"#), "--train").unwrap_err();
            let shared = "`episodes`, `steps`, `batch`, `lr`, `min_lr`, `warmup`, `weight_decay`, `grad_clip`";
            let want = format!("--train: unknown field `step`, expected one of {shared}, {own}, `seed`, `log_every`");
            assert!(e.starts_with(&want), "{e}");
        }
        refused(crate::tiny::TrainConfig::shipped(), "`log_sigma_mean`, `log_sigma_std`, `sigma_lo`, `sigma_hi`");
        refused(crate::fastwam::TrainConfig::shipped(), "`stats_episodes`, `train_shift`, `action_weight`");
        let motus = "`stats_episodes`, `train_shift`, `train_timesteps`, `video_weight`, `action_weight`";
        refused(crate::motus::TrainConfig::shipped(), motus);
    }
}
