//! LayerNorm (with or without affine) and RMSNorm; statistics always in f32.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// `(x − mean) / sqrt(var + eps)` over the last dim (biased variance), two-pass in f32,
/// cast back to the input dtype.
pub fn layer_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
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

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = layer_norm(x, self.eps)?;
        match &self.affine {
            None => Ok(y),
            Some((w, b)) => y.broadcast_mul(w)?.broadcast_add(b),
        }
    }
}

/// `x / sqrt(mean(x²) + eps) · g` over the last dim, accumulated in f32.
#[derive(Clone, Debug)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f32,
}

impl RmsNorm {
    /// RMSNorm with a learned `weight` of size `dim`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get(dim, "weight")?, eps: eps as f32 })
    }

    pub fn from_weight(weight: Tensor, eps: f64) -> Self {
        Self { weight, eps: eps as f32 }
    }
}

impl Module for RmsNorm {
    /// Fused kernel for inference; the composed (differentiable) form when gradients are tracked.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() {
            candle_nn::ops::rms_norm_slow(x, &self.weight, self.eps)
        } else {
            candle_nn::ops::rms_norm(&x.contiguous()?, &self.weight, self.eps)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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
    }
}
