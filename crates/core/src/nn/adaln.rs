//! AdaLN modulation and gated residuals.
//!
//! On CUDA each is one fused pass when `shift`/`scale`/`gate` broadcast as per-group rows
//! ([`super::fused::group_rows`]); [`layer_norm_modulate`] fuses the preceding LayerNorm too.

use candle_core::{DType, Result, Tensor};

#[cfg(feature = "cuda")]
use super::fused::{self, Kernel};
use crate::op_times::{self, Op};

/// `x·(1 + scale) + shift`, broadcasting `shift`/`scale` over the token axes.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let _p = op_times::scope(Op::Modulate, x);
    #[cfg(feature = "cuda")]
    if fused::applies(Kernel::Modulate, x)
        && fused::kernel_dtype(x.dtype())
        && shift.dtype() == x.dtype()
        && scale.dtype() == x.dtype()
    {
        if let (Some(a), Some(b)) = (fused::group_rows_of(x, shift), fused::group_rows_of(x, scale)) {
            if a.rows_per_group == b.rows_per_group && a.group_stride == b.group_stride {
                return super::cuda_kernels::modulate(&x.contiguous()?, shift, scale, a);
            }
        }
    }
    x.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)
}

/// `LN(x)·(1 + scale) + shift` (LayerNorm without affine over the last dim, then
/// [`modulate`]): one kernel on CUDA, exactly `modulate(&layer_norm(x, eps)?, shift, scale)`
/// on the CPU.
pub fn layer_norm_modulate(x: &Tensor, shift: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
    layer_norm_modulate_to(x, shift, scale, eps, x.dtype())
}

/// [`layer_norm_modulate`] with the result in `out` (e.g. the bf16 input of the next GEMM from
/// an f32 residual stream): on CUDA the kernel writes `out` directly (no cast kernel); on the CPU
/// exactly `layer_norm_modulate(..)?.to_dtype(out)`.
pub fn layer_norm_modulate_to(x: &Tensor, shift: &Tensor, scale: &Tensor, eps: f64, out: DType) -> Result<Tensor> {
    if let Some(y) = super::norm::fused_layer_norm(x, eps, None, Some((shift, scale)), out)? {
        return Ok(y);
    }
    modulate(&super::layer_norm(x, eps)?, shift, scale)?.to_dtype(out)
}

/// `h + gate·y`, broadcasting `gate` over the token axes; `y` is cast to `h`'s dtype first (an
/// f32 residual stream takes a bf16 sub-layer output as is; on CUDA without a cast kernel).
pub fn gated_add(h: &Tensor, gate: &Tensor, y: &Tensor) -> Result<Tensor> {
    let _p = op_times::scope(Op::Residual, h);
    #[cfg(feature = "cuda")]
    if fused::applies(Kernel::GatedAdd, h)
        && fused::kernel_dtype(h.dtype())
        && gate.dtype() == h.dtype()
        && (y.dtype() == h.dtype() || (h.dtype() == DType::F32 && y.dtype() == DType::BF16))
        && y.dims() == h.dims()
    {
        if let Some(g) = fused::group_rows_of(h, gate) {
            return super::cuda_kernels::gated_add(&h.contiguous()?, gate, &y.contiguous()?, g);
        }
    }
    h + y.to_dtype(h.dtype())?.broadcast_mul(gate)?
}

/// `h + y`, `y` cast to `h`'s dtype first (an ungated residual; on CUDA an f32 stream takes a
/// bf16 `y` in one pass, without a cast kernel).
pub fn residual_add(h: &Tensor, y: &Tensor) -> Result<Tensor> {
    let _p = op_times::scope(Op::Residual, h);
    #[cfg(feature = "cuda")]
    if fused::applies(Kernel::GatedAdd, h) {
        if let Some(out) = super::cuda_kernels::add_f32_bf16(h, y)? {
            return Ok(out);
        }
    }
    h + y.to_dtype(h.dtype())?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn modulate_and_gate_broadcast_per_row() {
        let d = &Device::Cpu;
        let x = Tensor::new(&[[1f32, 2.], [3., 4.]], d).unwrap();
        let shift = Tensor::new(&[[0.5f32, -0.5]], d).unwrap();
        let scale = Tensor::new(&[[1f32, 0.]], d).unwrap();
        let y = modulate(&x, &shift, &scale).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(y, vec![vec![2.5, 1.5], vec![6.5, 3.5]]);
        let g = gated_add(&x, &Tensor::new(&[[2f32, 0.]], d).unwrap(), &x).unwrap();
        assert_eq!(g.to_vec2::<f32>().unwrap(), vec![vec![3., 2.], vec![9., 4.]]);
        // the ungated residual widens a bf16 sub-layer output to the f32 stream
        let y = Tensor::new(&[[0.5f32, -1.], [2., 0.25]], d).unwrap().to_dtype(DType::BF16).unwrap();
        let r = residual_add(&x, &y).unwrap();
        assert_eq!(r.dtype(), DType::F32);
        assert_eq!(r.to_vec2::<f32>().unwrap(), vec![vec![1.5, 1.], vec![5., 4.25]]);
        // the fused form is the composition on the CPU, bit for bit
        let ln = layer_norm_modulate(&x, &shift, &scale, 1e-6).unwrap().to_vec2::<f32>().unwrap();
        let comp = modulate(&crate::nn::layer_norm(&x, 1e-6).unwrap(), &shift, &scale).unwrap();
        assert_eq!(ln, comp.to_vec2::<f32>().unwrap());
    }
}
