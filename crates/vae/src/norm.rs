//! `RMS_norm` of the Wan VAEs (spec §2): an L2 normalisation over the channel axis, always
//! computed in f32.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use wamachine_core::nn::video;

/// `y = x / max(‖x‖₂, 1e-12) · √C · γ`, the norm over the channels at each position; no mean
/// subtraction, no bias. Works on `[.., C, H, W]` (the channel axis is the third from last),
/// so the same module serves the frame-major 5-D tensors and the per-frame 4-D ones of the
/// attention block. Statistics and scaling run in f32 (also on the bf16 path), the result is
/// cast back to the input dtype.
#[derive(Clone, Debug)]
pub struct RmsNorm {
    /// `√C · γ` as f32 `[C, 1, 1]`.
    scale: Tensor,
}

impl RmsNorm {
    /// `gamma` of shape `[C, 1, 1, 1]` (`images=False`: residual blocks and heads) or
    /// `[C, 1, 1]` (`images=True`: the attention block), read in f32.
    pub fn new(dim: usize, images: bool, vb: VarBuilder) -> Result<Self> {
        let shape: &[usize] = if images { &[dim, 1, 1] } else { &[dim, 1, 1, 1] };
        let gamma = vb.get_with_hints_dtype(shape, "gamma", Init::Const(1.0), DType::F32)?;
        let scale = (gamma.reshape((dim, 1, 1))? * (dim as f64).sqrt())?;
        Ok(Self { scale })
    }
}

impl RmsNorm {
    /// `SiLU(RMS_norm(x))`, the pair before every conv of the residual blocks and heads; one
    /// fused pass on CUDA.
    pub fn forward_silu(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(y) = video::channel_rms_norm(x, &self.scale, true)? {
            return Ok(y);
        }
        self.forward(x)?.silu()
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(y) = video::channel_rms_norm(x, &self.scale, false)? {
            return Ok(y);
        }
        let dtype = x.dtype();
        let channels = match x.rank() {
            r @ 4.. => r - 3,
            r => candle_core::bail!("RMS_norm expects [.., C, H, W], got rank {r}"),
        };
        let x = x.to_dtype(DType::F32)?;
        let norm = x.sqr()?.sum_keepdim(channels)?.sqrt()?.maximum(1e-12)?;
        x.broadcast_div(&norm)?.broadcast_mul(&self.scale)?.to_dtype(dtype)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{tensor, vb_of};
    use candle_core::IndexOp;

    #[test]
    fn normalises_each_position_over_the_channels() {
        let (c, t, h, w) = (5, 2, 3, 2);
        let gamma = tensor(&[c, 1, 1, 1], 4);
        let norm = RmsNorm::new(c, false, vb_of(vec![("gamma", gamma.clone())])).unwrap();
        let x = tensor(&[1, t, c, h, w], 5);
        // one all-zero position: the 1e-12 floor keeps it zero instead of NaN
        let zeros = Tensor::zeros((1, 1, c, 1, 1), DType::F32, x.device()).unwrap();
        let x = x.slice_assign(&[0..1, 1..2, 0..c, 2..3, 1..2], &zeros).unwrap();
        let y = norm.forward(&x).unwrap();
        let g = gamma.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for ti in 0..t {
            for i in 0..h {
                for j in 0..w {
                    let v = x.i((0, ti, .., i, j)).unwrap().to_vec1::<f32>().unwrap();
                    let n = v.iter().map(|a| (a * a) as f64).sum::<f64>().sqrt().max(1e-12);
                    let got = y.i((0, ti, .., i, j)).unwrap().to_vec1::<f32>().unwrap();
                    for ci in 0..c {
                        let want = (v[ci] as f64 / n * (c as f64).sqrt() * g[ci] as f64) as f32;
                        assert!((got[ci] - want).abs() < 1e-6, "{got:?} vs {want}");
                    }
                }
            }
        }
        // the attention variant on a 4-D per-frame tensor gives the same numbers
        let norm4 = RmsNorm::new(c, true, vb_of(vec![("gamma", gamma.reshape((c, 1, 1)).unwrap())])).unwrap();
        let y4 = norm4.forward(&x.reshape((t, c, h, w)).unwrap()).unwrap();
        assert_eq!(
            y4.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
    }
}
