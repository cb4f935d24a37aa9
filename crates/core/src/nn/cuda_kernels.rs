//! Launchers of the fused kernels in `kernels/*.cu` (PTX built by `build.rs`, JIT-compiled by
//! the driver on first use). Each takes tensors whose layout the caller has checked (see
//! [`super::fused`]) and returns a fresh contiguous tensor on the same device and stream.

use candle_core::cuda_backend::cudarc::driver::{
    sys, CudaSlice, CudaView, DevicePtr, DeviceRepr, LaunchConfig, PushKernelArg,
};
use candle_core::cuda_backend::{CudaDType, WrapErr};
use candle_core::op::BackpropOp;
use candle_core::{bail, CudaDevice, CudaStorage, DType, Device, Layout, Result, Shape, Storage, Tensor};
use half::bf16;

use super::fused::GroupRows;

const NORM_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/norm.ptx"));
const ELEMENTWISE_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/elementwise.ptx"));
const FLASH_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/flash_attn.ptx"));
const CHANNEL_NORM_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/channel_norm.ptx"));
const CHANNEL_BIAS_PTX: &str = include_str!(concat!(env!("OUT_DIR"), "/channel_bias.ptx"));

const NORM_MODULE: &str = "wamachine_norm";
const ELEMENTWISE_MODULE: &str = "wamachine_elementwise";
const FLASH_MODULE: &str = "wamachine_flash_attn";
const CHANNEL_NORM_MODULE: &str = "wamachine_channel_norm";
const CHANNEL_BIAS_MODULE: &str = "wamachine_channel_bias";

/// Largest row the norm kernels hold in registers (128 threads × 32).
pub const MAX_NORM_DIM: usize = 4096;
/// Head dims of the flash-attention kernel.
pub const FLASH_HEAD_DIMS: [usize; 3] = [32, 64, 128];

fn cuda_device(t: &Tensor) -> Result<CudaDevice> {
    match t.device() {
        Device::Cuda(d) => Ok(d.clone()),
        _ => bail!("fused kernel called on a non-CUDA tensor"),
    }
}

fn view<'a, T: CudaDType>(s: &'a Storage, l: &Layout) -> Result<CudaView<'a, T>> {
    match s {
        Storage::Cuda(c) => Ok(c.as_cuda_slice::<T>()?.slice(l.start_offset()..)),
        _ => bail!("fused kernel: not a CUDA tensor"),
    }
}

fn wrap<T: CudaDType>(out: CudaSlice<T>, dev: &CudaDevice, shape: impl Into<Shape>) -> Tensor {
    Tensor::from_storage(
        Storage::Cuda(CudaStorage::wrap_cuda_slice(out, dev.clone())),
        shape,
        BackpropOp::none(),
        false,
    )
}

fn suffix(dtype: DType) -> Result<&'static str> {
    match dtype {
        DType::F32 => Ok("f32"),
        DType::BF16 => Ok("bf16"),
        d => bail!("fused kernel: unsupported dtype {d:?}"),
    }
}

fn grid_rows_cols(rows: usize, cols: usize, threads: u32) -> LaunchConfig {
    LaunchConfig {
        grid_dim: (rows as u32, cols.div_ceil(threads as usize) as u32, 1),
        block_dim: (threads, 1, 1),
        shared_mem_bytes: 0,
    }
}

macro_rules! by_dtype {
    ($dtype:expr, $f:ident ( $($arg:expr),* )) => {
        match $dtype {
            DType::F32 => $f::<f32>($($arg),*),
            DType::BF16 => $f::<bf16>($($arg),*),
            d => bail!("fused kernel: unsupported dtype {d:?}"),
        }
    };
}

/// `LN(x) [·w + b] [·(1 + scale) + shift]` over the last dim; `x` contiguous, D ≤ 4096, every
/// tensor in `x`'s dtype; `shift`/`scale` share one [`GroupRows`]. The result is in `out`
/// (`x`'s dtype, or bf16 for an f32 `x`).
pub(crate) fn layer_norm(
    x: &Tensor,
    eps: f64,
    affine: Option<(&Tensor, &Tensor)>,
    modulation: Option<(&Tensor, &Tensor, GroupRows)>,
    out: DType,
) -> Result<Tensor> {
    match (x.dtype(), out) {
        (DType::F32, DType::F32) => layer_norm_t::<f32, f32>(x, eps, affine, modulation, "layer_norm_f32"),
        (DType::BF16, DType::BF16) => layer_norm_t::<bf16, bf16>(x, eps, affine, modulation, "layer_norm_bf16"),
        (DType::F32, DType::BF16) => layer_norm_t::<f32, bf16>(x, eps, affine, modulation, "layer_norm_f32_to_bf16"),
        (a, b) => bail!("layer_norm kernel: {a:?} -> {b:?} not built"),
    }
}

fn layer_norm_t<T: CudaDType + DeviceRepr, O: CudaDType + DeviceRepr>(
    x: &Tensor,
    eps: f64,
    affine: Option<(&Tensor, &Tensor)>,
    modulation: Option<(&Tensor, &Tensor, GroupRows)>,
    name: &str,
) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let d = x.dim(candle_core::D::Minus1)?;
    let rows = x.elem_count() / d.max(1);
    let (xs, xl) = x.storage_and_layout();
    let xv = view::<T>(&xs, xl)?;
    let aff = affine.map(|(w, b)| (w.storage_and_layout(), b.storage_and_layout()));
    let md = modulation.map(|(sh, sc, g)| (sh.storage_and_layout(), sc.storage_and_layout(), g));
    let (wv, bv) = match &aff {
        Some(((ws, wl), (bs, bl))) => (view::<T>(ws, wl)?, view::<T>(bs, bl)?),
        None => (view::<T>(&xs, xl)?, view::<T>(&xs, xl)?),
    };
    let (shv, scv, rpg, ld) = match &md {
        Some(((shs, shl), (scs, scl), g)) => {
            (view::<T>(shs, shl)?, view::<T>(scs, scl)?, g.rows_per_group as u32, g.group_stride as u64)
        }
        None => (view::<T>(&xs, xl)?, view::<T>(&xs, xl)?, 1, 0),
    };
    let flags = u32::from(affine.is_some()) | (u32::from(modulation.is_some()) << 1);
    let mut out = unsafe { dev.alloc::<O>(rows * d)? };
    // the vectorized kernel reads runs of 8 elements: every row it reads must start 16-byte aligned
    let bytes = std::mem::size_of::<T>();
    let aligned = |l: &Layout| aligned16(l, bytes);
    let v8 = d % 8 == 0
        && aligned(xl)
        && aff.as_ref().is_none_or(|((_, wl), (_, bl))| aligned(wl) && aligned(bl))
        && md.as_ref().is_none_or(|((_, shl), (_, scl), g)| {
            aligned(shl) && aligned(scl) && (g.group_stride * bytes).is_multiple_of(16)
        });
    let name = if v8 { format!("{name}_v8") } else { name.to_string() };
    let f = dev.get_or_load_custom_func(&name, NORM_MODULE, NORM_PTX)?;
    let (d32, eps32) = (d as u32, eps as f32);
    let mut b = f.builder();
    b.arg(&xv).arg(&mut out).arg(&wv).arg(&bv).arg(&shv).arg(&scv).arg(&d32).arg(&rpg).arg(&ld).arg(&flags).arg(&eps32);
    let cfg = LaunchConfig { grid_dim: (rows as u32, 1, 1), block_dim: (128, 1, 1), shared_mem_bytes: 0 };
    unsafe { b.launch(cfg) }.w()?;
    Ok(wrap(out, &dev, x.shape().clone()))
}

/// `x·rsqrt(mean(x²) + eps)·w` over the last dim, f32 inside, result in `x`'s dtype; `x`
/// contiguous, D ≤ 4096; `w` `[D]` in f32 or `x`'s dtype.
pub(crate) fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> Result<Tensor> {
    let name = match (x.dtype(), w.dtype()) {
        (DType::F32, DType::F32) => "rms_norm_f32_f32",
        (DType::BF16, DType::F32) => "rms_norm_bf16_f32",
        (DType::BF16, DType::BF16) => "rms_norm_bf16_bf16",
        (a, b) => bail!("rms_norm kernel: unsupported dtypes {a:?} / {b:?}"),
    };
    match (x.dtype(), w.dtype()) {
        (DType::F32, _) => rms_norm_t::<f32, f32>(x, w, eps, name),
        (DType::BF16, DType::F32) => rms_norm_t::<bf16, f32>(x, w, eps, name),
        _ => rms_norm_t::<bf16, bf16>(x, w, eps, name),
    }
}

fn rms_norm_t<T: CudaDType + DeviceRepr, W: CudaDType + DeviceRepr>(
    x: &Tensor,
    w: &Tensor,
    eps: f32,
    name: &str,
) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let d = x.dim(candle_core::D::Minus1)?;
    let rows = x.elem_count() / d.max(1);
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let xv = view::<T>(&xs, xl)?;
    let wv = view::<W>(&ws, wl)?;
    let mut out = unsafe { dev.alloc::<T>(rows * d)? };
    let d32 = d as u32;
    if d <= 256 {
        let f = dev.get_or_load_custom_func(&format!("{name}_warp"), NORM_MODULE, NORM_PTX)?;
        let rows64 = rows as u64;
        let mut b = f.builder();
        b.arg(&xv).arg(&mut out).arg(&wv).arg(&rows64).arg(&d32).arg(&eps);
        let cfg =
            LaunchConfig { grid_dim: (rows.div_ceil(4) as u32, 1, 1), block_dim: (128, 1, 1), shared_mem_bytes: 0 };
        unsafe { b.launch(cfg) }.w()?;
    } else {
        let f = dev.get_or_load_custom_func(name, NORM_MODULE, NORM_PTX)?;
        let mut b = f.builder();
        b.arg(&xv).arg(&mut out).arg(&wv).arg(&d32).arg(&eps);
        let cfg = LaunchConfig { grid_dim: (rows as u32, 1, 1), block_dim: (128, 1, 1), shared_mem_bytes: 0 };
        unsafe { b.launch(cfg) }.w()?;
    }
    Ok(wrap(out, &dev, x.shape().clone()))
}

/// `x·(1 + scale) + shift`, `x` contiguous, `shift`/`scale` per-group rows in `x`'s dtype.
pub(crate) fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor, g: GroupRows) -> Result<Tensor> {
    by_dtype!(x.dtype(), modulate_t(x, shift, scale, g))
}

fn modulate_t<T: CudaDType + DeviceRepr>(x: &Tensor, shift: &Tensor, scale: &Tensor, g: GroupRows) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let d = x.dim(candle_core::D::Minus1)?;
    let (xs, xl) = x.storage_and_layout();
    let (shs, shl) = shift.storage_and_layout();
    let (scs, scl) = scale.storage_and_layout();
    let (xv, shv, scv) = (view::<T>(&xs, xl)?, view::<T>(&shs, shl)?, view::<T>(&scs, scl)?);
    let mut out = unsafe { dev.alloc::<T>(g.rows * d)? };
    let f =
        dev.get_or_load_custom_func(&format!("modulate_{}", suffix(x.dtype())?), ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let (d32, rpg, ld) = (d as u32, g.rows_per_group as u32, g.group_stride as u64);
    let mut b = f.builder();
    b.arg(&xv).arg(&shv).arg(&scv).arg(&mut out).arg(&d32).arg(&rpg).arg(&ld);
    unsafe { b.launch(grid_rows_cols(g.rows, d, 256)) }.w()?;
    Ok(wrap(out, &dev, x.shape().clone()))
}

/// `h + gate·y`, `h` and `y` contiguous of one shape, `gate` per-group rows in `h`'s dtype; `y`
/// in `h`'s dtype, or bf16 with an f32 `h`.
pub(crate) fn gated_add(h: &Tensor, gate: &Tensor, y: &Tensor, g: GroupRows) -> Result<Tensor> {
    match (h.dtype(), y.dtype()) {
        (DType::F32, DType::F32) => gated_add_t::<f32, f32>(h, gate, y, g, "gated_add_f32"),
        (DType::BF16, DType::BF16) => gated_add_t::<bf16, bf16>(h, gate, y, g, "gated_add_bf16"),
        (DType::F32, DType::BF16) => gated_add_t::<f32, bf16>(h, gate, y, g, "gated_add_f32_bf16"),
        (a, b) => bail!("gated_add kernel: {a:?} + {b:?} not built"),
    }
}

fn gated_add_t<T: CudaDType + DeviceRepr, V: CudaDType + DeviceRepr>(
    h: &Tensor,
    gate: &Tensor,
    y: &Tensor,
    g: GroupRows,
    name: &str,
) -> Result<Tensor> {
    let dev = cuda_device(h)?;
    let d = h.dim(candle_core::D::Minus1)?;
    let (hs, hl) = h.storage_and_layout();
    let (gs, gl) = gate.storage_and_layout();
    let (ys, yl) = y.storage_and_layout();
    let (hv, gv, yv) = (view::<T>(&hs, hl)?, view::<T>(&gs, gl)?, view::<V>(&ys, yl)?);
    let mut out = unsafe { dev.alloc::<T>(g.rows * d)? };
    // 8 columns per thread where every row of h, the gate and y starts on 16 bytes
    let (t_bytes, v_bytes) = (std::mem::size_of::<T>(), std::mem::size_of::<V>());
    let v8 = d.is_multiple_of(8)
        && g.group_stride.is_multiple_of(8)
        && aligned16(hl, t_bytes)
        && aligned16(gl, t_bytes)
        && aligned16(yl, v_bytes);
    let (name, cfg) = if v8 {
        (format!("{name}_v8"), grid_rows_cols(g.rows, d / 8, 128))
    } else {
        (name.to_string(), grid_rows_cols(g.rows, d, 256))
    };
    let f = dev.get_or_load_custom_func(&name, ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let (d32, rpg, ld) = (d as u32, g.rows_per_group as u32, g.group_stride as u64);
    let mut b = f.builder();
    b.arg(&hv).arg(&gv).arg(&yv).arg(&mut out).arg(&d32).arg(&rpg).arg(&ld);
    unsafe { b.launch(cfg) }.w()?;
    Ok(wrap(out, &dev, h.shape().clone()))
}

/// `act(x + bias)`: `x` contiguous `[.., N]`, `bias` `[N]` contiguous, one dtype; `act` 0 none,
/// 1 GELU (erf), 2 GELU (tanh), 3 SiLU.
pub(crate) fn bias_act(x: &Tensor, bias: &Tensor, act: u32) -> Result<Tensor> {
    by_dtype!(x.dtype(), bias_act_t(x, bias, act))
}

fn bias_act_t<T: CudaDType + DeviceRepr>(x: &Tensor, bias: &Tensor, act: u32) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let d = x.dim(candle_core::D::Minus1)?;
    let rows = x.elem_count() / d.max(1);
    let (xs, xl) = x.storage_and_layout();
    let (bs, bl) = bias.storage_and_layout();
    let (xv, bv) = (view::<T>(&xs, xl)?, view::<T>(&bs, bl)?);
    let mut out = unsafe { dev.alloc::<T>(rows * d)? };
    let f =
        dev.get_or_load_custom_func(&format!("bias_act_{}", suffix(x.dtype())?), ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let d32 = d as u32;
    let mut b = f.builder();
    b.arg(&xv).arg(&bv).arg(&mut out).arg(&d32).arg(&act);
    unsafe { b.launch(grid_rows_cols(rows, d, 256)) }.w()?;
    Ok(wrap(out, &dev, x.shape().clone()))
}

/// `act(x / max(‖x‖₂, 1e-12) · scale)` over the channel axis of `x` [N, C, P] (contiguous, f32
/// or bf16), `scale` [C] f32 contiguous; `act` SiLU when `silu`, else identity.
pub(crate) fn channel_rms_norm(x: &Tensor, scale: &Tensor, n: usize, c: usize, p: usize, silu: bool) -> Result<Tensor> {
    by_dtype!(x.dtype(), channel_rms_norm_t(x, scale, n, c, p, silu))
}

fn channel_rms_norm_t<T: CudaDType + DeviceRepr>(
    x: &Tensor,
    scale: &Tensor,
    n: usize,
    c: usize,
    p: usize,
    silu: bool,
) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let (xs, xl) = x.storage_and_layout();
    let (ss, sl) = scale.storage_and_layout();
    let (xv, sv) = (view::<T>(&xs, xl)?, view::<f32>(&ss, sl)?);
    let mut out = unsafe { dev.alloc::<T>(n * c * p)? };
    let f = dev.get_or_load_custom_func(
        &format!("channel_rms_norm_{}", suffix(x.dtype())?),
        CHANNEL_NORM_MODULE,
        CHANNEL_NORM_PTX,
    )?;
    let (c32, p64, positions, silu32) = (c as u32, p as u64, (n * p) as u64, silu as u32);
    let mut b = f.builder();
    b.arg(&xv).arg(&sv).arg(&mut out).arg(&c32).arg(&p64).arg(&positions).arg(&silu32);
    let cfg =
        LaunchConfig { grid_dim: ((n * p).div_ceil(256) as u32, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
    unsafe { b.launch(cfg) }.w()?;
    Ok(wrap(out, &dev, x.shape().clone()))
}

/// In place on `y` [N, C, P] (a fresh contiguous buffer): `y += bias[c] (+ residual)`; `bias`
/// [C] and `residual` [N, C, P] contiguous in `y`'s dtype.
pub(crate) fn channel_bias_add<T: CudaDType + DeviceRepr + candle_core::WithDType>(
    dev: &CudaDevice,
    y: &mut CudaSlice<T>,
    bias: &Tensor,
    residual: Option<&Tensor>,
    c: usize,
    p: usize,
) -> Result<()> {
    let (bs, bl) = bias.storage_and_layout();
    let bv = view::<T>(&bs, bl)?;
    let rs = residual.map(|r| r.storage_and_layout());
    let rv = match &rs {
        Some((s, l)) => view::<T>(s, l)?,
        None => view::<T>(&bs, bl)?,
    };
    let f = dev.get_or_load_custom_func(
        &format!("channel_bias_add_{}", suffix(T::DTYPE)?),
        CHANNEL_BIAS_MODULE,
        CHANNEL_BIAS_PTX,
    )?;
    let n = y.len();
    let (c32, p64, n64, has_residual) = (c as u32, p as u64, n as u64, u32::from(residual.is_some()));
    let mut b = f.builder();
    b.arg(y).arg(&bv).arg(&rv).arg(&has_residual);
    b.arg(&c32).arg(&p64).arg(&n64);
    let cfg = LaunchConfig { grid_dim: (n.div_ceil(256) as u32, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
    unsafe { b.launch(cfg) }.w()?;
    Ok(())
}

/// Whether a tensor of `elem_bytes`-byte elements with layout `l` starts on a 16-byte boundary
/// (the vectorized kernels' loads).
fn aligned16(l: &Layout, elem_bytes: usize) -> bool {
    (l.start_offset() * elem_bytes).is_multiple_of(16)
}

/// Whether `t` (contiguous) can be read 16 bytes at a time in runs of 8 elements.
fn flat8(t: &Tensor) -> bool {
    t.is_contiguous() && t.elem_count().is_multiple_of(8) && aligned16(t.layout(), t.dtype().size_in_bytes())
}

fn flat_grid(n: usize) -> LaunchConfig {
    LaunchConfig { grid_dim: ((n / 8).div_ceil(256) as u32, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 }
}

/// `act(x)` elementwise (`act` as in [`bias_act`]); `None` when `x` is not contiguous in runs of 8.
pub(crate) fn act(x: &Tensor, act: u32) -> Result<Option<Tensor>> {
    if !flat8(x) {
        return Ok(None);
    }
    by_dtype!(x.dtype(), act_t(x, act)).map(Some)
}

fn act_t<T: CudaDType + DeviceRepr>(x: &Tensor, act: u32) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let n = x.elem_count();
    let (xs, xl) = x.storage_and_layout();
    let xv = view::<T>(&xs, xl)?;
    let mut out = unsafe { dev.alloc::<T>(n)? };
    let f = dev.get_or_load_custom_func(&format!("act_{}", suffix(x.dtype())?), ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let n64 = n as u64;
    let mut b = f.builder();
    b.arg(&xv).arg(&mut out).arg(&n64).arg(&act);
    unsafe { b.launch(flat_grid(n)) }.w()?;
    Ok(wrap(out, &dev, x.shape().clone()))
}

/// `h + y` for an f32 `h` and a bf16 `y` of one shape; `None` when either is not contiguous in
/// runs of 8.
pub(crate) fn add_f32_bf16(h: &Tensor, y: &Tensor) -> Result<Option<Tensor>> {
    if h.dtype() != DType::F32 || y.dtype() != DType::BF16 || h.dims() != y.dims() || !flat8(h) || !flat8(y) {
        return Ok(None);
    }
    let dev = cuda_device(h)?;
    let n = h.elem_count();
    let (hs, hl) = h.storage_and_layout();
    let (ys, yl) = y.storage_and_layout();
    let (hv, yv) = (view::<f32>(&hs, hl)?, view::<bf16>(&ys, yl)?);
    let mut out = unsafe { dev.alloc::<f32>(n)? };
    let f = dev.get_or_load_custom_func("add_f32_bf16", ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let n64 = n as u64;
    let mut b = f.builder();
    b.arg(&hv).arg(&yv).arg(&mut out).arg(&n64);
    unsafe { b.launch(flat_grid(n)) }.w()?;
    Ok(Some(wrap(out, &dev, h.shape().clone())))
}

/// RoPE of `x` `[.., N, d]` (contiguous) with f32 `cos`/`sin` `[N, d/2]` (contiguous);
/// `interleaved` pairs (2j, 2j+1), else (j, j + d/2). f32 math, result in `x`'s dtype.
pub(crate) fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor, interleaved: bool) -> Result<Tensor> {
    by_dtype!(x.dtype(), rope_t(x, cos, sin, interleaved))
}

fn rope_t<T: CudaDType + DeviceRepr>(x: &Tensor, cos: &Tensor, sin: &Tensor, interleaved: bool) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let dims = x.dims();
    let (n, d) = (dims[dims.len() - 2], dims[dims.len() - 1]);
    let rows = x.elem_count() / d.max(1);
    let (xs, xl) = x.storage_and_layout();
    let (cs, cl) = cos.storage_and_layout();
    let (ss, sl) = sin.storage_and_layout();
    let (xv, cv, sv) = (view::<T>(&xs, xl)?, view::<f32>(&cs, cl)?, view::<f32>(&ss, sl)?);
    let mut out = unsafe { dev.alloc::<T>(rows * d)? };
    let f =
        dev.get_or_load_custom_func(&format!("rope_{}", suffix(x.dtype())?), ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let (n32, d32, pairing) = (n as u32, d as u32, u32::from(interleaved));
    let mut b = f.builder();
    b.arg(&xv).arg(&cv).arg(&sv).arg(&mut out).arg(&n32).arg(&d32).arg(&pairing);
    unsafe { b.launch(grid_rows_cols(rows, d / 2, 128)) }.w()?;
    Ok(wrap(out, &dev, x.shape().clone()))
}

/// `softmax(logits·scale + mask)` over the last dim, f32 inside, result in the logits' dtype;
/// `logits` contiguous `[.., Nq, Nk]`, `mask` f32 `[Nq, Nk]` contiguous.
pub(crate) fn softmax(logits: &Tensor, mask: Option<&Tensor>, scale: f32) -> Result<Tensor> {
    by_dtype!(logits.dtype(), softmax_t(logits, mask, scale))
}

fn softmax_t<T: CudaDType + DeviceRepr>(logits: &Tensor, mask: Option<&Tensor>, scale: f32) -> Result<Tensor> {
    let dev = cuda_device(logits)?;
    let dims = logits.dims();
    let (nq, nk) = (dims[dims.len() - 2], dims[dims.len() - 1]);
    let rows = logits.elem_count() / nk.max(1);
    let (xs, xl) = logits.storage_and_layout();
    let xv = view::<T>(&xs, xl)?;
    let ms = mask.map(|m| m.storage_and_layout());
    let mv = match &ms {
        Some((s, l)) => Some(view::<f32>(s, l)?),
        None => None,
    };
    let mut out = unsafe { dev.alloc::<T>(rows * nk)? };
    let f = dev.get_or_load_custom_func(
        &format!("softmax_{}", suffix(logits.dtype())?),
        ELEMENTWISE_MODULE,
        ELEMENTWISE_PTX,
    )?;
    let (nk32, nq32, has_mask) = (nk as u32, nq as u32, i32::from(mask.is_some()));
    let mut b = f.builder();
    b.arg(&xv);
    match &mv {
        Some(v) => b.arg(v),
        None => b.arg(&xv),
    };
    b.arg(&mut out).arg(&nk32).arg(&nq32).arg(&has_mask).arg(&scale);
    let cfg = LaunchConfig { grid_dim: (rows as u32, 1, 1), block_dim: (256, 1, 1), shared_mem_bytes: 0 };
    unsafe { b.launch(cfg) }.w()?;
    Ok(wrap(out, &dev, logits.shape().clone()))
}

/// One segment of a joint sequence as the flash kernel reads it (`struct Seg` of
/// `flash_attn.cu`): `n` rows of a `[B, H, n, D]` tensor, strides in elements.
#[repr(C)]
#[derive(Clone, Copy, Default)]
struct Seg {
    p: u64,
    sb: i64,
    sh: i64,
    sn: i64,
    n: i32,
    pad: i32,
}

/// Up to [`MAX_JOINT_SEGMENTS`] segments, concatenated along the token axis (`struct Segs`).
#[repr(C)]
#[derive(Clone, Copy, Default)]
struct Segs([Seg; MAX_JOINT_SEGMENTS]);

// SAFETY: plain old data laid out as the kernel's `Segs` (#[repr(C)], device pointers as u64).
unsafe impl DeviceRepr for Segs {}

/// Most segments per operand of [`flash_attention`].
pub const MAX_JOINT_SEGMENTS: usize = 3;

/// Where the split-key flash kernel writes its partial results (`struct Partial` of
/// `flash_attn.cu`): O_s `[splits, B, H, Nq, D]` and lse_s `[splits, B, H, Nq]`, both f32.
#[repr(C)]
#[derive(Clone, Copy)]
struct Partial {
    o: u64,
    lse: u64,
    tiles: i32,
    splits: i32,
}

// SAFETY: plain old data laid out as the kernel's `Partial` (#[repr(C)], device pointers as u64).
unsafe impl DeviceRepr for Partial {}

/// Query rows and keys of one flash block and key tile (`BM`, `BN` of `flash_attn.cu`).
const FLASH_TILE: usize = 64;

/// Fused attention of bf16 `q` `[B, H, Nq, D]`, `k`/`v` `[B, H, Nk, D]`, each given as up to
/// [`MAX_JOINT_SEGMENTS`] segments concatenated along the token axis (read in place; head dim
/// contiguous, any other strides; the caller checks that batch, heads and D agree), D ∈
/// [`FLASH_HEAD_DIMS`], optional additive f32 `mask` `[Nq, Nk]` (last dim contiguous). Returns
/// `[B, H, Nq, D]` as a transposed view of a contiguous `[B, Nq, H, D]`. A grid too small for
/// the GPU splits the keys over blocks and merges the partial softmaxes
/// ([`super::attention::key_splits`], [`Kernel::SplitKeys`](super::fused::Kernel::SplitKeys));
/// one that fills it with 128-row blocks uses them
/// ([`Kernel::FlashWide`](super::fused::Kernel::FlashWide)).
pub(crate) fn flash_attention(
    q: &[&Tensor],
    k: &[&Tensor],
    v: &[&Tensor],
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let counts = [q.len(), k.len(), v.len()];
    if counts.iter().any(|&n| n == 0 || n > MAX_JOINT_SEGMENTS) || k.len() != v.len() {
        bail!("flash attention: {counts:?} q/k/v segments (1..={MAX_JOINT_SEGMENTS} each, as many k as v)");
    }
    let dev = cuda_device(q[0])?;
    let (b, h, _, d) = q[0].dims4()?;
    let tokens = |ts: &[&Tensor]| ts.iter().map(|t| t.dim(2)).sum::<Result<usize>>();
    let (nq, nk) = (tokens(q)?, tokens(k)?);
    let all: Vec<&Tensor> = q.iter().chain(k).chain(v).copied().collect();
    let storages: Vec<_> = all.iter().map(|t| t.storage_and_layout()).collect();
    let views: Vec<CudaView<bf16>> = storages.iter().map(|(s, l)| view::<bf16>(s, l)).collect::<Result<_>>()?;
    let stream = dev.cuda_stream();
    // the guards record the reads once the launch is queued (dropped after it)
    let ptrs: Vec<_> = views.iter().map(|v| v.device_ptr(&stream)).collect();
    let segs = |first: usize, n: usize| -> Result<Segs> {
        let mut s = Segs::default();
        for (slot, i) in s.0.iter_mut().zip(first..first + n) {
            let st = all[i].layout().stride();
            let n = all[i].dim(2)? as i32;
            *slot = Seg { p: ptrs[i].0, sb: st[0] as i64, sh: st[1] as i64, sn: st[2] as i64, n, pad: 0 };
        }
        Ok(s)
    };
    let (qs, ks, vs) = (segs(0, q.len())?, segs(q.len(), k.len())?, segs(q.len() + k.len(), v.len())?);
    let ms = mask.map(|m| m.storage_and_layout());
    let mv = match &ms {
        Some((s, l)) => Some(view::<f32>(s, l)?),
        None => None,
    };
    let mask_guard = mv.as_ref().map(|m| m.device_ptr(&stream));
    // a null mask pointer when there is none (the kernels read it only with `has_mask`)
    let mask_ptr: u64 = mask_guard.as_ref().map_or(0, |g| g.0);
    let mask_ld = mask.map_or(0i64, |m| m.layout().stride()[0] as i64);
    let mut out = unsafe { dev.alloc::<bf16>(b * nq * h * d)? };
    let (h32, has_mask) = (h as i32, i32::from(mask.is_some()));
    let scale_log2 = (scale * std::f64::consts::LOG2_E) as f32;
    use super::fused::{is_enabled, Kernel};
    let q_blocks = nq.div_ceil(FLASH_TILE);
    let sms = stream.context().attribute(sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT).w()?;
    let sms = sms.max(1) as usize;
    let (splits, tiles) = if is_enabled(Kernel::SplitKeys) {
        super::attention::key_splits(q_blocks * h * b, nk.div_ceil(FLASH_TILE), sms)
    } else {
        (1, nk.div_ceil(FLASH_TILE))
    };
    // 128-row blocks where they still fill every multiprocessor: single segments, D = 128, no
    // mask (faster at Cosmos's shapes; with a mask at D = 32 and 64 the 64-row blocks are)
    let wide = splits == 1
        && counts == [1, 1, 1]
        && d == 128
        && mask.is_none()
        && is_enabled(Kernel::FlashWide)
        && nq.div_ceil(2 * FLASH_TILE) * h * b >= sms;
    if wide {
        let f = dev.get_or_load_custom_func("flash_attn_wide_bf16_d128", FLASH_MODULE, FLASH_PTX)?;
        // Q (128 rows) + K + V tiles (64 rows each), bf16, in dynamic shared memory
        let smem = (4 * FLASH_TILE * d * 2) as u32;
        f.set_attribute(sys::CUfunction_attribute::CU_FUNC_ATTRIBUTE_MAX_DYNAMIC_SHARED_SIZE_BYTES, smem as i32).w()?;
        let mut bld = f.builder();
        bld.arg(&qs).arg(&ks).arg(&vs).arg(&mask_ptr);
        bld.arg(&mut out).arg(&h32).arg(&mask_ld).arg(&has_mask).arg(&scale_log2);
        let cfg = LaunchConfig {
            grid_dim: (nq.div_ceil(2 * FLASH_TILE) as u32, h as u32, b as u32),
            block_dim: (128, 1, 1),
            shared_mem_bytes: smem,
        };
        unsafe { bld.launch(cfg) }.w()?;
    } else if splits == 1 {
        let joint = if counts.iter().any(|&n| n > 1) { "joint_" } else { "" };
        let f = dev.get_or_load_custom_func(&format!("flash_attn_{joint}bf16_d{d}"), FLASH_MODULE, FLASH_PTX)?;
        let mut bld = f.builder();
        bld.arg(&qs).arg(&ks).arg(&vs).arg(&mask_ptr);
        bld.arg(&mut out).arg(&h32).arg(&mask_ld).arg(&has_mask).arg(&scale_log2);
        let cfg = LaunchConfig {
            grid_dim: (q_blocks as u32, h as u32, b as u32),
            block_dim: (128, 1, 1),
            shared_mem_bytes: 0,
        };
        unsafe { bld.launch(cfg) }.w()?;
    } else {
        let rows = b * h * nq;
        let part_o = unsafe { dev.alloc::<f32>(splits * rows * d)? };
        let part_lse = unsafe { dev.alloc::<f32>(splits * rows)? };
        let (po, pl) = (part_o.device_ptr(&stream), part_lse.device_ptr(&stream));
        let part = Partial { o: po.0, lse: pl.0, tiles: tiles as i32, splits: splits as i32 };
        let f = dev.get_or_load_custom_func(&format!("flash_attn_split_bf16_d{d}"), FLASH_MODULE, FLASH_PTX)?;
        let mut bld = f.builder();
        bld.arg(&qs).arg(&ks).arg(&vs).arg(&mask_ptr);
        bld.arg(&h32).arg(&mask_ld).arg(&has_mask).arg(&scale_log2).arg(&part);
        let cfg = LaunchConfig {
            grid_dim: ((q_blocks * splits) as u32, h as u32, b as u32),
            block_dim: (128, 1, 1),
            shared_mem_bytes: 0,
        };
        unsafe { bld.launch(cfg) }.w()?;
        let f = dev.get_or_load_custom_func(&format!("flash_combine_d{d}"), FLASH_MODULE, FLASH_PTX)?;
        let (b32, nq32) = (b as i32, nq as i32);
        let mut bld = f.builder();
        bld.arg(&part).arg(&mut out).arg(&b32).arg(&h32).arg(&nq32);
        let threads = rows * d / 4;
        let cfg = LaunchConfig {
            grid_dim: (threads.div_ceil(256) as u32, 1, 1),
            block_dim: (256, 1, 1),
            shared_mem_bytes: 0,
        };
        unsafe { bld.launch(cfg) }.w()?;
        drop((po, pl));
    }
    drop((ptrs, mask_guard));
    wrap(out, &dev, (b, nq, h, d)).transpose(1, 2)
}

/// Enqueues the empty marker kernel `dit_span_begin` or `dit_span_end` (kernel traces).
pub fn span_marker(device: &Device, begin: bool) -> Result<()> {
    let Device::Cuda(dev) = device else { return Ok(()) };
    let name = if begin { "dit_span_begin" } else { "dit_span_end" };
    let f = dev.get_or_load_custom_func(name, ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let cfg = LaunchConfig { grid_dim: (1, 1, 1), block_dim: (1, 1, 1), shared_mem_bytes: 0 };
    unsafe { f.builder().launch(cfg) }.w()?;
    Ok(())
}

/// Enqueues a kernel that keeps the GPU busy for `ns` nanoseconds (profiling helper).
pub fn spin(device: &Device, ns: u64) -> Result<()> {
    let Device::Cuda(dev) = device else { return Ok(()) };
    let f = dev.get_or_load_custom_func("spin_ns", ELEMENTWISE_MODULE, ELEMENTWISE_PTX)?;
    let mut b = f.builder();
    b.arg(&ns);
    let cfg = LaunchConfig { grid_dim: (1, 1, 1), block_dim: (1, 1, 1), shared_mem_bytes: 0 };
    unsafe { b.launch(cfg) }.w()?;
    Ok(())
}

/// RMSNorm (per head: `w` `[d]`; across heads: `w` `[H·d]`) then optional RoPE (f32 `cos`/`sin`
/// `[N, d/2]`, `interleaved` or halves) of a projection output `x` `[B, N, H·d]` whose rows are
/// evenly strided with contiguous channels ([`row_stride`](crate::layout::row_stride): a
/// contiguous tensor, or a column block of a fused q/k/v output); returns a contiguous
/// `[B, N, H·d]`. d ∈ {32, 64, 128, 256}, H ≤ 32.
pub(crate) fn qk_norm_rope(
    x: &Tensor,
    heads: usize,
    w: &Tensor,
    eps: f32,
    rope: Option<(&Tensor, &Tensor, bool)>,
) -> Result<Tensor> {
    let name = match (x.dtype(), w.dtype()) {
        (DType::F32, DType::F32) => "qk_norm_rope_f32_f32",
        (DType::BF16, DType::F32) => "qk_norm_rope_bf16_f32",
        (DType::BF16, DType::BF16) => "qk_norm_rope_bf16_bf16",
        (a, b) => bail!("qk_norm_rope kernel: unsupported dtypes {a:?} / {b:?}"),
    };
    match (x.dtype(), w.dtype()) {
        (DType::F32, _) => qk_norm_rope_t::<f32, f32>(x, heads, w, eps, rope, name),
        (DType::BF16, DType::F32) => qk_norm_rope_t::<bf16, f32>(x, heads, w, eps, rope, name),
        _ => qk_norm_rope_t::<bf16, bf16>(x, heads, w, eps, rope, name),
    }
}

fn qk_norm_rope_t<T: CudaDType + DeviceRepr, W: CudaDType + DeviceRepr>(
    x: &Tensor,
    heads: usize,
    w: &Tensor,
    eps: f32,
    rope: Option<(&Tensor, &Tensor, bool)>,
    name: &str,
) -> Result<Tensor> {
    let dev = cuda_device(x)?;
    let (b, n, c) = x.dims3()?;
    let d = c / heads;
    let Some(x_ld) = crate::layout::row_stride(x) else {
        bail!("qk_norm_rope kernel: x {:?} with strides {:?} is not evenly strided rows", x.dims(), x.stride())
    };
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let (xv, wv) = (view::<T>(&xs, xl)?, view::<W>(&ws, wl)?);
    let tables = rope.map(|(cos, sin, _)| (cos.storage_and_layout(), sin.storage_and_layout()));
    let (cv, sv) = match &tables {
        Some(((cs, cl), (ss, sl))) => (Some(view::<f32>(cs, cl)?), Some(view::<f32>(ss, sl)?)),
        None => (None, None),
    };
    let mut out = unsafe { dev.alloc::<T>(b * n * c)? };
    // the vectorized kernel: runs of 8 channels, 16-byte aligned rows, weights and tables
    let v8 = c <= MAX_NORM_DIM
        && aligned16(xl, std::mem::size_of::<T>())
        && (x_ld * std::mem::size_of::<T>()).is_multiple_of(16)
        && aligned16(wl, std::mem::size_of::<W>())
        && tables.as_ref().is_none_or(|((_, cl), (_, sl))| aligned16(cl, 4) && aligned16(sl, 4));
    let name = if v8 { format!("{name}_v8") } else { name.to_string() };
    let f = dev.get_or_load_custom_func(&name, NORM_MODULE, NORM_PTX)?;
    let full = u32::from(w.elem_count() == c && heads > 1);
    let mode = match rope {
        None => 0u32,
        Some((_, _, false)) => 1,
        Some((_, _, true)) => 2,
    };
    let (n32, h32, d32, x_ld) = (n as u32, heads as u32, d as u32, x_ld as u64);
    let mut bld = f.builder();
    bld.arg(&xv).arg(&mut out).arg(&wv);
    match (&cv, &sv) {
        (Some(cv), Some(sv)) => bld.arg(cv).arg(sv),
        _ => bld.arg(&wv).arg(&wv),
    };
    bld.arg(&x_ld).arg(&n32).arg(&h32).arg(&d32).arg(&full).arg(&mode).arg(&eps);
    let cfg = LaunchConfig { grid_dim: ((b * n) as u32, 1, 1), block_dim: (128, 1, 1), shared_mem_bytes: 0 };
    unsafe { bld.launch(cfg) }.w()?;
    Ok(wrap(out, &dev, (b, n, c)))
}
