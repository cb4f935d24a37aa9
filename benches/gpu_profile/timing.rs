//! Helpers shared by the sections: GPU timing with CUDA events, the device-bound op breakdown,
//! relative errors against a CPU reference, seeded GPU/CPU input pairs.

use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Shape, Tensor};
use serde_json::{json, Value};
use wamachine_core::cuda::{self, EventClock};
use wamachine_core::op_times::{self, OpTimes};
use wamachine_solver::SeededNoise;

pub const GIB: f64 = (1u64 << 30) as f64;

pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    if s.is_empty() {
        f64::NAN
    } else {
        s[s.len() / 2]
    }
}

pub fn min(v: &[f64]) -> f64 {
    v.iter().cloned().fold(f64::INFINITY, f64::min)
}

/// GPU ms of one call of `f`: events around it, after `warm` untimed calls; median of `reps`.
pub fn gpu_ms(dev: &Device, warm: usize, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, Vec<f64>)> {
    for _ in 0..warm {
        f()?;
    }
    dev.synchronize()?;
    let mut clock = EventClock::new(dev)?;
    let mut v = Vec::with_capacity(reps);
    for _ in 0..reps {
        clock.begin();
        f()?;
        clock.end();
        v.push(clock.try_take_ms()?);
    }
    Ok((median(&v), v))
}

/// (device-bound GPU ms, host enqueue ms, op breakdown) of one call of `f`, with a spin
/// kernel of `spin_ms` queued in front.
pub fn device_bound(dev: &Device, spin_ms: f64, mut f: impl FnMut() -> Result<()>) -> Result<(f64, f64, OpTimes)> {
    f()?;
    dev.synchronize()?;
    op_times::start(dev)?;
    cuda::spin(dev, spin_ms)?;
    let mut clock = EventClock::new(dev)?;
    let t0 = Instant::now();
    clock.begin();
    f()?;
    clock.end();
    let host = t0.elapsed().as_secs_f64() * 1e3;
    let ms = clock.try_take_ms()?;
    let ops = op_times::finish()?;
    Ok((ms, host, ops))
}

pub fn ops_json(ops: &OpTimes, total_ms: f64) -> Value {
    let mut m = serde_json::Map::new();
    for (op, (n, ms)) in &ops.per_op {
        m.insert(op.name().into(), json!({ "calls": n, "ms": ms }));
    }
    m.insert("other".into(), json!({ "ms": total_ms - ops.total_ms() }));
    Value::Object(m)
}

pub fn ops_line(ops: &OpTimes, total_ms: f64) -> String {
    let mut parts: Vec<String> =
        ops.per_op.iter().map(|(op, (n, ms))| format!("{} {ms:.2} ({n})", op.name())).collect();
    parts.push(format!("other {:.2}", total_ms - ops.total_ms()));
    parts.join(", ")
}

fn to_cpu_f64(t: &Tensor) -> Result<Tensor> {
    Ok(t.to_device(&Device::Cpu)?.to_dtype(DType::F64)?)
}

/// (‖a − b‖/‖b‖, max|a − b|/max|b|); NaN if `a` is not finite.
pub fn rel_err(a: &Tensor, b: &Tensor) -> Result<(f64, f64)> {
    let (a, b) = (to_cpu_f64(a)?, to_cpu_f64(b)?);
    if a.dims() != b.dims() {
        bail!("shape {:?} vs {:?}", a.dims(), b.dims());
    }
    let d = (&a - &b)?;
    let finite = a.flatten_all()?.to_vec1::<f64>()?.iter().all(|v| v.is_finite());
    if !finite {
        return Ok((f64::NAN, f64::NAN));
    }
    let n = d.sqr()?.sum_all()?.to_scalar::<f64>()?.sqrt();
    let r = b.sqr()?.sum_all()?.to_scalar::<f64>()?.sqrt();
    let dm = d.abs()?.max_all()?.to_scalar::<f64>()?;
    let bm = b.abs()?.max_all()?.to_scalar::<f64>()?;
    Ok((n / r.max(1e-30), dm / bm.max(1e-30)))
}

/// Seeded N(0, 1) `shape` rounded to `dtype`, returned on the GPU and as f32 on the CPU.
pub fn pair(rng: &mut SeededNoise, shape: impl Into<Shape>, dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
    let t = rng.standard_normal(shape, &Device::Cpu)?.to_dtype(dtype)?;
    Ok((t.to_device(dev)?, t.to_dtype(DType::F32)?))
}

/// Bytes in use in the memory pool, after a synchronize.
pub fn weights_in_use(dev: &Device) -> Result<u64> {
    dev.synchronize()?;
    Ok(cuda::memory(dev)?.used_bytes)
}
