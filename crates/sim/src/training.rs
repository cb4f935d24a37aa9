//! The optimisation pieces every trainer of the task shares (candle autograd): the learning-rate
//! schedule, the weight initialisation by rule, AdamW with and without weight decay, global
//! gradient-norm clipping, the exponential moving average of the weights, the training loop
//! that drives them ([`optimize`]), a model folder's training log ([`read_log`]), and a recipe's
//! fields overridden from JSON (the trainers' `--train` and size flags).

use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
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

/// AdamW (β = 0.9, 0.99; ε = 1e-8) over every variable: weight decay on the matrices (rank ≥ 2),
/// none on vectors (biases, norm weights, modulation tables of rank 1).
pub struct AdamPair {
    decay: AdamW,
    plain: AdamW,
    vars: Vec<Var>,
}

impl AdamPair {
    /// The optimizer of `vars`.
    pub fn new(vars: Vec<Var>, lr: f64, weight_decay: f64) -> candle_core::Result<Self> {
        let (decay, plain): (Vec<Var>, Vec<Var>) = vars.iter().cloned().partition(|v| v.rank() >= 2);
        let params = |wd| ParamsAdamW { lr, beta1: 0.9, beta2: 0.99, eps: 1e-8, weight_decay: wd };
        Ok(Self { decay: AdamW::new(decay, params(weight_decay))?, plain: AdamW::new(plain, params(0.0))?, vars })
    }

    /// One update from the gradients of `loss`, clipped to global norm `grad_clip` (0: off), at
    /// learning rate `lr`; returns the norm before clipping.
    pub fn step(&mut self, loss: &Tensor, lr: f64, grad_clip: f64) -> candle_core::Result<f64> {
        let mut grads = loss.backward()?;
        let norm = clip(&mut grads, &self.vars, grad_clip)?;
        self.decay.set_learning_rate(lr);
        self.plain.set_learning_rate(lr);
        self.decay.step(&grads)?;
        self.plain.step(&grads)?;
        Ok(norm)
    }
}

/// Global-norm gradient clipping: `g ← g · min(1, max_norm / ‖g‖)`; returns `‖g‖` before clipping.
pub fn clip(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> candle_core::Result<f64> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    let norm = sq.sqrt();
    if max_norm > 0.0 && norm > max_norm {
        let scale = max_norm / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), g.affine(scale, 0.0)?);
            }
        }
    }
    Ok(norm)
}

/// Exponential moving average of every variable, `w̄ ← d·w̄ + (1 − d)·w` with the warm-up
/// `d = min(decay, (1 + n)/(10 + n))` at step n; `decay = 0` turns it off.
pub struct Ema {
    decay: f64,
    vars: Vec<(Var, Tensor)>,
}

impl Ema {
    pub fn new(varmap: &VarMap, decay: f64) -> candle_core::Result<Self> {
        let data = varmap.data().lock().expect("varmap lock");
        let vars = data
            .values()
            .map(|v| Ok((v.clone(), v.as_tensor().detach().copy()?)))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { decay, vars })
    }

    pub fn update(&mut self, step: usize) -> candle_core::Result<()> {
        if self.decay <= 0.0 {
            return Ok(());
        }
        let d = self.decay.min((1.0 + step as f64) / (10.0 + step as f64));
        for (var, avg) in &mut self.vars {
            *avg = ((&*avg * d)? + (var.as_tensor().detach() * (1.0 - d))?)?;
        }
        Ok(())
    }

    /// Writes the averages into the variables (the model then holds the EMA weights).
    pub fn store(&self) -> candle_core::Result<()> {
        if self.decay <= 0.0 {
            return Ok(());
        }
        for (var, avg) in &self.vars {
            var.set(avg)?;
        }
        Ok(())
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

/// How a training loop ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopEnd {
    /// Steps run (fewer than `steps` only when `max_seconds` stopped the loop).
    pub steps_done: usize,
    /// Mean seconds per step after the first (the first includes the lazy allocations).
    pub seconds_per_step: f64,
}

/// The training loop over the variables of `varmap` but those named in `frozen` (buffers a
/// checkpoint stores, held fixed): step k takes the learning rate
/// [`lr_at`]`(k)`, the losses of `losses(k)`, one AdamW step on `loss` (gradients clipped) and
/// one EMA update; every `log_every` steps and at the last one a [`CurvePoint`] goes to
/// `on_point`; the loop stops early once `max_seconds` have passed since `started`. At the end
/// the variables hold the EMA weights. `TRAIN_PROFILE` set in the environment prints each step's
/// seconds of `losses` and of backward + optimizer.
pub fn optimize<const N: usize, E: From<candle_core::Error>>(
    varmap: &VarMap,
    frozen: &[&str],
    opt: &Optimization,
    started: Instant,
    mut losses: impl FnMut(usize) -> Result<StepLosses<N>, E>,
    mut on_point: impl FnMut(CurvePoint<N>),
) -> Result<LoopEnd, E> {
    let trainable: Vec<Var> = {
        let data = varmap.data().lock().expect("varmap lock");
        data.iter().filter(|(name, _)| !frozen.contains(&name.as_str())).map(|(_, v)| v.clone()).collect()
    };
    let mut adam = AdamPair::new(trainable, opt.lr, opt.weight_decay)?;
    let mut ema = Ema::new(varmap, opt.ema_decay)?;
    let profile = std::env::var_os("TRAIN_PROFILE").is_some();
    let (mut sums, mut count, mut steps_done, mut after_first) = ([0f64; N], 0usize, 0, None);
    for step in 0..opt.steps {
        let lr = lr_at(opt.lr, opt.min_lr, opt.warmup, opt.steps, step);
        let t_losses = Instant::now();
        let StepLosses { loss, logged } = losses(step)?;
        let t_opt = Instant::now();
        adam.step(&loss, lr, opt.grad_clip)?;
        ema.update(step)?;
        steps_done = step + 1;
        if step == 0 {
            after_first = Some(Instant::now());
        }
        if profile {
            eprintln!(
                "profile: data + forward {:.3} s, backward + optimizer {:.3} s",
                (t_opt - t_losses).as_secs_f64(),
                t_opt.elapsed().as_secs_f64()
            );
        }
        for (sum, x) in sums.iter_mut().zip(&logged) {
            *sum += x.to_scalar::<f32>()? as f64;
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
    ema.store()?;
    let seconds_per_step = match after_first {
        Some(t) if steps_done > 1 => t.elapsed().as_secs_f64() / (steps_done - 1) as f64,
        _ => started.elapsed().as_secs_f64(),
    };
    Ok(LoopEnd { steps_done, seconds_per_step })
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
        let losses = |_: usize| -> candle_core::Result<StepLosses<1>> {
            let loss = (&w - 3.0)?.sqr()?.sum_all()?;
            Ok(StepLosses { loss: loss.clone(), logged: [loss] })
        };
        let mut record = |l: &StepLosses<1>| seen.push(l.loss.to_scalar::<f32>().unwrap() as f64);
        let end = optimize(
            &varmap,
            &[],
            &opt,
            Instant::now(),
            |k| {
                let l = losses(k)?;
                record(&l);
                Ok::<_, candle_core::Error>(l)
            },
            |p| points.push(p),
        )
        .unwrap();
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
            optimize(&varmap, &[], &Optimization { max_seconds: Some(1.0), ..opt }, started, losses, |_| ()).unwrap();
        assert_eq!(end.steps_done, 1);
    }

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Recipe {
        steps: usize,
        lr: f64,
    }

    #[test]
    fn json_overrides_replace_named_fields_and_refuse_bad_ones() {
        let base = || Recipe { steps: 10, lr: 0.5 };
        assert_eq!(with_json_overrides(base(), None, "--train"), Ok(base()));
        assert_eq!(with_json_overrides(base(), Some(r#"{"steps": 3}"#), "--train"), Ok(Recipe { steps: 3, lr: 0.5 }));
        for bad in [r#"{"step": 3}"#, r#"{"steps": "3"}"#, "[1]", "{"] {
            let e = with_json_overrides(base(), Some(bad), "--train").unwrap_err();
            assert!(e.starts_with("--train: "), "{bad}: {e}");
        }
    }
}
