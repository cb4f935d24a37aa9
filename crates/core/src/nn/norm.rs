//! LayerNorm (with or without affine) and RMSNorm; statistics always in f32.
//!
//! On CUDA (f32/bf16, D ≤ 4096) each is one fused kernel ([`super::fused`]) that also takes an
//! AdaLN modulation ([`super::layer_norm_modulate`]); the CPU path is the op composition below.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

#[cfg(feature = "cuda")]
use super::fused::{self, Kernel};
use crate::op_times::{self, Op};

/// The fused LayerNorm kernel, when it applies: `LN(x) [·w + b] [·(1 + scale) + shift]`, all
/// tensors in `x`'s dtype, `w`/`b` of shape `[D]`, `shift`/`scale` per-group rows of `x`.
#[cfg(feature = "cuda")]
pub(crate) fn fused_layer_norm(
    x: &Tensor,
    eps: f64,
    affine: Option<(&Tensor, &Tensor)>,
    modulation: Option<(&Tensor, &Tensor)>,
    out: DType,
) -> Result<Option<Tensor>> {
    let d = x.dim(D::Minus1)?;
    let dt = x.dtype();
    if !fused::applies(Kernel::LayerNorm, x)
        || !fused::kernel_dtype(dt)
        || d == 0
        || d > super::cuda_kernels::MAX_NORM_DIM
        || !(out == dt || (dt == DType::F32 && out == DType::BF16))
    {
        return Ok(None);
    }
    if let Some((w, b)) = affine {
        if w.dtype() != dt || b.dtype() != dt || w.dims() != [d] || b.dims() != [d] {
            return Ok(None);
        }
    }
    let groups = match modulation {
        None => None,
        Some((shift, scale)) => {
            if shift.dtype() != dt || scale.dtype() != dt {
                return Ok(None);
            }
            match (fused::group_rows_of(x, shift), fused::group_rows_of(x, scale)) {
                (Some(a), Some(b)) if a.rows_per_group == b.rows_per_group && a.group_stride == b.group_stride => {
                    Some((shift, scale, a))
                }
                _ => return Ok(None),
            }
        }
    };
    let _p = op_times::scope(Op::Norm, x);
    let x = x.contiguous()?;
    let affine = match affine {
        Some((w, b)) => Some((w.contiguous()?, b.contiguous()?)),
        None => None,
    };
    super::cuda_kernels::layer_norm(&x, eps, affine.as_ref().map(|(w, b)| (w, b)), groups, out).map(Some)
}

#[cfg(not(feature = "cuda"))]
pub(crate) fn fused_layer_norm(
    _: &Tensor,
    _: f64,
    _: Option<(&Tensor, &Tensor)>,
    _: Option<(&Tensor, &Tensor)>,
    _: DType,
) -> Result<Option<Tensor>> {
    Ok(None)
}

/// `(x − mean) / sqrt(var + eps)` over the last dim (biased variance), two-pass in f32,
/// cast back to the input dtype.
pub fn layer_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
    if let Some(y) = fused_layer_norm(x, eps, None, None, x.dtype())? {
        return Ok(y);
    }
    let _p = op_times::scope(Op::Norm, x);
    let dtype = x.dtype();
    let x = x.to_dtype(DType::F32)?;
    let centered = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
    let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
    centered.broadcast_div(&(var + eps)?.sqrt()?)?.to_dtype(dtype)
}

/// LayerNorm over the last dim; `affine = None` is the parameter-free variant the DiTs use
/// before every modulated sub-layer.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    affine: Option<(Tensor, Tensor)>,
    eps: f64,
}

impl LayerNorm {
    /// LayerNorm without weight and bias.
    pub fn no_affine(eps: f64) -> Self {
        Self { affine: None, eps }
    }

    /// LayerNorm with `weight` and `bias` of size `dim` read from `vb`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get(dim, "weight")?;
        let bias = vb.get(dim, "bias")?;
        Ok(Self { affine: Some((weight, bias)), eps })
    }
}

impl LayerNorm {
    /// [`Module::forward`] with the result in `dtype` (an f32 stream normed straight into a
    /// bf16 GEMM input: one kernel on CUDA, no cast pass).
    pub fn forward_to(&self, x: &Tensor, dtype: DType) -> Result<Tensor> {
        if let Some(y) = fused_layer_norm(x, self.eps, self.affine.as_ref().map(|(w, b)| (w, b)), None, dtype)? {
            return Ok(y);
        }
        self.forward(x)?.to_dtype(dtype)
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(y) = fused_layer_norm(x, self.eps, self.affine.as_ref().map(|(w, b)| (w, b)), None, x.dtype())? {
            return Ok(y);
        }
        let y = layer_norm(x, self.eps)?;
        match &self.affine {
            None => Ok(y),
            Some((w, b)) => y.broadcast_mul(w)?.broadcast_add(b),
        }
    }
}

/// `x / sqrt(mean(x²) + eps) · g` over the last dim, computed in f32 whatever the input dtype
/// (as TransformerEngine and the Wan code do), the result cast back to the input dtype.
#[derive(Clone, Debug)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f32,
}

impl RmsNorm {
    /// RMSNorm with a learned `weight` of size `dim`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self::from_weight(vb.get(dim, "weight")?, eps))
    }

    pub fn from_weight(weight: Tensor, eps: f64) -> Self {
        Self { weight, eps: eps as f32 }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn eps(&self) -> f32 {
        self.eps
    }
}

impl Module for RmsNorm {
    /// Fused kernel for inference; the composed (differentiable) form when gradients are tracked.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() {
            // (a weight of another dtype, e.g. an f32 norm on bf16 activations, is cast to x's)
            return candle_nn::ops::rms_norm_slow(x, &self.weight.to_dtype(x.dtype())?, self.eps);
        }
        let _p = op_times::scope(Op::Norm, x);
        #[cfg(feature = "cuda")]
        {
            let d = x.dim(D::Minus1)?;
            let dtypes_ok = matches!(
                (x.dtype(), self.weight.dtype()),
                (DType::F32, DType::F32) | (DType::BF16, DType::F32) | (DType::BF16, DType::BF16)
            );
            if fused::applies(Kernel::RmsNorm, x)
                && dtypes_ok
                && d > 0
                && d <= super::cuda_kernels::MAX_NORM_DIM
                && self.weight.dims() == [d]
            {
                return super::cuda_kernels::rms_norm(&x.contiguous()?, &self.weight.contiguous()?, self.eps);
            }
        }
        let y = candle_nn::ops::rms_norm(
            &x.to_dtype(DType::F32)?.contiguous()?,
            &self.weight.to_dtype(DType::F32)?,
            self.eps,
        )?;
        y.to_dtype(x.dtype())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn forward_to_is_forward_then_cast() {
        let d = &Device::Cpu;
        let x = Tensor::new(&[[1f32, -2., 3.5, 0.25], [10., 11., 9., 12.5]], d).unwrap();
        let ln = LayerNorm {
            affine: Some((
                Tensor::new(&[1f32, 0.5, 2., -1.], d).unwrap(),
                Tensor::new(&[0f32, 1., -1., 0.5], d).unwrap(),
            )),
            eps: 1e-6,
        };
        for dtype in [DType::F32, DType::BF16] {
            let got = ln.forward_to(&x, dtype).unwrap();
            assert_eq!(got.dtype(), dtype);
            let want = ln.forward(&x).unwrap().to_dtype(dtype).unwrap();
            let (g, w) = (got.to_dtype(DType::F32).unwrap(), want.to_dtype(DType::F32).unwrap());
            assert_eq!(g.to_vec2::<f32>().unwrap(), w.to_vec2::<f32>().unwrap());
        }
    }

    #[test]
    fn layer_norm_is_two_pass_and_exact_for_offset_rows() {
        // A row with a large mean: one-pass E[x²]−E[x]² would lose digits here.
        let row: Vec<f32> = (0..8).map(|i| 1000.0 + i as f32 * 0.5).collect();
        let x = Tensor::new(row.as_slice(), &Device::Cpu).unwrap().reshape((1, 8)).unwrap();
        let y = LayerNorm::no_affine(1e-6).forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mean = row.iter().map(|&v| v as f64).sum::<f64>() / 8.0;
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / 8.0;
        for (yi, xi) in y.iter().zip(&row) {
            let want = (*xi as f64 - mean) / (var + 1e-6).sqrt();
            assert!((*yi as f64 - want).abs() < 1e-5, "{yi} vs {want}");
        }
    }

    #[test]
    fn affine_and_rms() {
        let d = &Device::Cpu;
        let x = Tensor::new(&[[1f32, 3.]], d).unwrap();
        let ln = LayerNorm {
            affine: Some((Tensor::new(&[2f32, 1.], d).unwrap(), Tensor::new(&[0f32, 1.], d).unwrap())),
            eps: 0.0,
        };
        assert_eq!(ln.forward(&x).unwrap().to_vec2::<f32>().unwrap(), vec![vec![-2.0, 2.0]]);
        let rms = RmsNorm::from_weight(Tensor::new(&[1f32, 2.], d).unwrap(), 0.0);
        let y = rms.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        let r = (5f32).sqrt();
        assert!((y[0][0] - 1.0 / r).abs() < 1e-6 && (y[0][1] - 6.0 / r).abs() < 1e-6);
        // bf16 input: statistics in f32, one rounding at the end.
        let xb = Tensor::new(&[[1f32, 3.]], d).unwrap().to_dtype(DType::BF16).unwrap();
        let yb = rms.forward(&xb).unwrap();
        assert_eq!(yb.dtype(), DType::BF16);
        let want = [half::bf16::from_f32(1.0 / r), half::bf16::from_f32(6.0 / r)];
        assert_eq!(yb.to_vec2::<half::bf16>().unwrap()[0], want.to_vec());
    }
}
