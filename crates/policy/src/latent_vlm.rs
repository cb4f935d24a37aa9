//! What stands in for Qwen3-VL on Motus's block-DCT road (the reacher models of `crates/sim`).
//! Motus's und expert reads the VLM's last hidden state `[L_u, W]` of (instruction, image),
//! computed by a frozen model; here a frozen, untrained map of the same two inputs to the same
//! width: the instruction's text embedding `T [M, D_t]` and the observation's latent
//! `c0 [C, 1, H, W]` (the block-DCT code of the model image `[primary | wrist]`, the image as
//! the model sees it). Token by token:
//!
//! ```text
//! text token m:    u_m = RMS(A_t · T[m])
//! image token p:   u_p = RMS(A_i · x_p + e_p)    x_p: the 2×2 latent patch p (4C values, channel
//!                                                slowest), row-major over the patch grid, as
//!                                                Qwen3-VL merges 2×2 patches into one token
//! features:        [u_0 … u_{M−1} ; u_0 … u_{P−1}]   (text then image, the deploy prompt's order)
//! ```
//!
//! `RMS(x) = x / sqrt(mean(x²) + 1e-6)` (the VLM's final RMSNorm, without a weight); the
//! matrices `A_t [W, D_t]`, `A_i [W, 4C]` and the position codes `e [P, W]` are fixed by the
//! model's maker (the reacher draws them from a seed) and never trained, as the VLM is frozen.

use candle_core::{DType, Tensor, D};
use wamachine_core::nn::{patchify, Patch};

use crate::error::{PolicyError, Result};

/// The frozen map (module docs).
#[derive(Clone, Debug)]
pub struct LatentVlm {
    /// `A_tᵀ [D_t, W]`.
    text: Tensor,
    /// `A_iᵀ [4C, W]`.
    image: Tensor,
    /// `e [P, W]`.
    position: Tensor,
}

/// The 2×2 token patch of the image tokens.
const PATCH: Patch = Patch { t: 1, h: 2, w: 2 };

impl LatentVlm {
    /// From `A_t [W, D_t]`, `A_i [W, 4C]` and the position codes `e [P, W]`.
    pub fn new(text: &Tensor, image: &Tensor, position: &Tensor) -> Result<Self> {
        let (w, _) = text.dims2()?;
        let (wi, n) = image.dims2()?;
        let (_, wp) = position.dims2()?;
        if wi != w || wp != w || n % PATCH.volume() != 0 {
            return Err(PolicyError::Usage(format!(
                "latent VLM: A_t {:?}, A_i {:?} and e {:?} must share the width W, A_i reading 4C values",
                text.dims(),
                image.dims(),
                position.dims()
            )));
        }
        Ok(Self { text: text.t()?.contiguous()?, image: image.t()?.contiguous()?, position: position.clone() })
    }

    /// The feature width W.
    pub fn width(&self) -> Result<usize> {
        Ok(self.text.dim(1)?)
    }

    /// Image tokens P (one per 2×2 latent patch).
    pub fn image_tokens(&self) -> Result<usize> {
        Ok(self.position.dim(0)?)
    }

    /// The features `[B, M + P, W]` of text embeddings `[B, M, D_t]` and latents `[B, C, 1, H, W]`.
    pub fn features(&self, text: &Tensor, latent: &Tensor) -> Result<Tensor> {
        let (b, _, dt) = text.dims3()?;
        let (bl, c, f, h, w) = latent.dims5()?;
        let (want_dt, n) = (self.text.dim(0)?, self.image.dim(0)?);
        let tokens = self.image_tokens()?;
        if dt != want_dt || bl != b || f != 1 || c * PATCH.volume() != n || (h / 2) * (w / 2) != tokens {
            return Err(PolicyError::Usage(format!(
                "latent VLM: text {:?} and latent {:?}; it reads [B, M, {want_dt}] and [B, {}, 1, H, W] with {tokens} 2×2 patches",
                text.dims(),
                latent.dims(),
                n / PATCH.volume()
            )));
        }
        let text = text.to_dtype(DType::F32)?.broadcast_matmul(&self.text)?;
        let patches = patchify(&latent.to_dtype(DType::F32)?, PATCH)?.reshape((b, tokens, n))?;
        let image = patches.broadcast_matmul(&self.image)?.broadcast_add(&self.position)?;
        Ok(rms(&Tensor::cat(&[&text, &image], 1)?)?)
    }
}

/// `x / sqrt(mean(x²) + 1e-6)` over the last dim.
fn rms(x: &Tensor) -> candle_core::Result<Tensor> {
    x.broadcast_div(&(x.sqr()?.mean_keepdim(D::Minus1)? + 1e-6)?.sqrt()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn text_then_patch_tokens_rms_normalised() {
        // W = 2, D_t = 2, C = 1: A_i reads the 4 values of a 2×2 patch; a 2×4 latent has 2 patches
        let a_t = t(&[1.0, 0.0, 0.0, 2.0], &[2, 2]);
        let a_i = t(&[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0], &[2, 4]);
        let e = t(&[0.0, 0.0, 1.0, -1.0], &[2, 2]);
        let vlm = LatentVlm::new(&a_t, &a_i, &e).unwrap();
        assert_eq!((vlm.width().unwrap(), vlm.image_tokens().unwrap()), (2, 2));
        let text = t(&[3.0, 4.0], &[1, 1, 2]);
        // rows [0 1 2 3; 4 5 6 7]: patch 0 = (0, 1, 4, 5), patch 1 = (2, 3, 6, 7)
        let latent = t(&[0., 1., 2., 3., 4., 5., 6., 7.], &[1, 1, 1, 2, 4]);
        let u = vlm.features(&text, &latent).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let rms = |x: [f64; 2]| {
            let r = ((x[0] * x[0] + x[1] * x[1]) / 2.0 + 1e-6).sqrt();
            [x[0] / r, x[1] / r]
        };
        // text: A_t·(3, 4) = (3, 8); patch 0: (0+1, 4+5) + (0, 0); patch 1: (2+3, 6+7) + (1, −1)
        for (got, want) in u.iter().zip([rms([3.0, 8.0]), rms([1.0, 9.0]), rms([6.0, 12.0])]) {
            assert!((got[0] as f64 - want[0]).abs() < 1e-5 && (got[1] as f64 - want[1]).abs() < 1e-5, "{u:?}");
        }
        let err = vlm.features(&text, &t(&[0.0; 8], &[1, 2, 1, 2, 2])).unwrap_err().to_string();
        assert!(err.contains("latent [1, 2, 1, 2, 2]"), "{err}");
        assert!(LatentVlm::new(&a_t, &a_i, &t(&[0.0; 3], &[1, 3])).is_err());
    }
}
