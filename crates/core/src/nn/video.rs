//! GPU paths of the video VAEs' convolutions and channel norms on frame-major tensors
//! `[B, T, C, H, W]` (CUDA, f32 or bf16). Each returns `None` where it does not apply — a CPU
//! tensor, another dtype, the kernel family off ([`super::fused`]) — and the caller then runs its
//! candle composition, the reference path.

use candle_core::{Result, Tensor};

#[cfg(feature = "cuda")]
use super::fused::{applies, kernel_dtype, Kernel};

/// Causal conv3d with the spatial conv per tap, bias and an optional residual, for the output
/// frames `t = first..T`: `y[b, t] = bias + Σ_τ conv2d(x[b, t − (kt − 1 − τ)], W[τ])
/// (+ residual[b, t − first])`, frames before 0 being zero. `x` [B, T, Cin, H, W], `taps`
/// [kt, Cout, Cin, kh, kw] (tap-major), `bias` [Cout], `residual` [B, T − first, Cout, H', W'];
/// symmetric spatial `padding`, spatial `stride`. A per-frame conv2d is the case `kt = 1`;
/// `first > 0` continues a sequence whose last frames lead `x` (the resumable encode).
///
/// On CUDA each tap is one cuDNN conv2d over the frames it reads, `t − s` for `t` from
/// `max(first, s)` (`s = kt − 1 − τ`), written into those output frames: the tap `s = 0` first
/// with β = 0, the rest accumulated with β = 1; bias and residual follow in one pass. No padding
/// frames, no copies.
pub fn causal_conv(
    x: &Tensor,
    taps: &Tensor,
    bias: &Tensor,
    residual: Option<&Tensor>,
    (padding, stride): (usize, usize),
    first: usize,
) -> Result<Option<Tensor>> {
    #[cfg(feature = "cuda")]
    if applies(Kernel::Conv, x) && kernel_dtype(x.dtype()) {
        let geometry = (padding, stride);
        return match x.dtype() {
            candle_core::DType::BF16 => causal_conv_t::<half::bf16>(x, taps, bias, residual, geometry, first),
            _ => causal_conv_t::<f32>(x, taps, bias, residual, geometry, first),
        }
        .map(Some);
    }
    let _ = (x, taps, bias, residual, padding, stride, first);
    Ok(None)
}

/// `act(x / max(‖x‖₂, 1e-12) · scale)` over the channel axis of `x` `[.., C, H, W]` (the third
/// from last), `scale` [C] in f32, `act` SiLU when `silu`; f32 statistics and math.
pub fn channel_rms_norm(x: &Tensor, scale: &Tensor, silu: bool) -> Result<Option<Tensor>> {
    #[cfg(feature = "cuda")]
    if applies(Kernel::ChannelNorm, x) && kernel_dtype(x.dtype()) && x.rank() >= 3 {
        let dims = x.dims();
        let r = dims.len();
        let (c, p) = (dims[r - 3], dims[r - 2] * dims[r - 1]);
        let n = x.elem_count() / (c * p).max(1);
        let x = x.contiguous()?;
        let scale = scale.to_dtype(candle_core::DType::F32)?.flatten_all()?.contiguous()?;
        if scale.elem_count() != c {
            candle_core::bail!("channel RMS norm: {} scales for {c} channels", scale.elem_count())
        }
        return super::cuda_kernels::channel_rms_norm(&x, &scale, n, c, p, silu).map(Some);
    }
    let _ = (x, scale, silu);
    Ok(None)
}

#[cfg(feature = "cuda")]
fn causal_conv_t<T>(
    x: &Tensor,
    taps: &Tensor,
    bias: &Tensor,
    residual: Option<&Tensor>,
    (padding, stride): (usize, usize),
    first: usize,
) -> Result<Tensor>
where
    T: candle_core::cuda_backend::CudaDType
        + candle_core::cuda_backend::cudarc::driver::DeviceRepr
        + candle_core::WithDType,
{
    use super::cudnn::{conv2d, ConvShape};
    use candle_core::op::BackpropOp;
    use candle_core::{bail, CudaStorage, Storage};

    let (b, t, cin, h, w) = x.dims5()?;
    let (kt, cout, tcin, kh, kw) = taps.dims5()?;
    if tcin != cin {
        bail!("causal conv: input has {cin} channels, the weight takes {tcin}")
    }
    if first >= t {
        bail!("causal conv: output from frame {first} of a {t}-frame input")
    }
    let frames = t - first;
    let dtype = x.dtype();
    let x = x.contiguous()?;
    let taps = taps.to_dtype(dtype)?.contiguous()?;
    let bias = bias.to_dtype(dtype)?.flatten_all()?.contiguous()?;
    if bias.elem_count() != cout {
        bail!("causal conv: {} biases for {cout} output channels", bias.elem_count())
    }
    let shape = |n: usize| ConvShape { dtype, n, cin, h, w, cout, kh, kw, padding, stride };
    let (ho, wo) = shape(1).out_hw()?;
    let residual = match residual {
        Some(r) => {
            if r.dims() != [b, frames, cout, ho, wo] {
                bail!("causal conv: residual {:?}, the output is {:?}", r.dims(), [b, frames, cout, ho, wo])
            }
            Some(r.to_dtype(dtype)?.contiguous()?)
        }
        None => None,
    };
    let dev = match x.device() {
        candle_core::Device::Cuda(d) => d.clone(),
        _ => bail!("causal conv: not a CUDA tensor"),
    };
    let (in_frame, out_frame, tap) = (cin * h * w, cout * ho * wo, cout * cin * kh * kw);
    let mut y = unsafe { dev.alloc::<T>(b * frames * out_frame)? };
    {
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = taps.storage_and_layout();
        let (Storage::Cuda(xs), Storage::Cuda(ws)) = (&*xs, &*ws) else { bail!("causal conv: not a CUDA tensor") };
        let (xs, ws) = (xs.as_cuda_slice::<T>()?, ws.as_cuda_slice::<T>()?);
        let (x0, w0) = (xl.start_offset(), wl.start_offset());
        for bi in 0..b {
            // shift s = kt − 1 − τ: tap τ reads frame t − s; shift 0 first (it covers every frame)
            for s in 0..kt.min(t) {
                let tau = kt - 1 - s;
                let t0 = first.max(s);
                let n = t - t0;
                let xv = xs.slice(x0 + (bi * t + t0 - s) * in_frame..x0 + (bi * t + t - s) * in_frame);
                let wv = ws.slice(w0 + tau * tap..w0 + (tau + 1) * tap);
                let mut yv = y.slice_mut((bi * frames + t0 - first) * out_frame..(bi + 1) * frames * out_frame);
                conv2d(&dev, &shape(n), &xv, &wv, &mut yv, s > 0)?;
            }
        }
    }
    super::cuda_kernels::channel_bias_add(&dev, &mut y, &bias, residual.as_ref(), cout, ho * wo)?;
    let storage = Storage::Cuda(CudaStorage::wrap_cuda_slice(y, dev));
    Ok(Tensor::from_storage(storage, (b, frames, cout, ho, wo), BackpropOp::none(), false))
}
