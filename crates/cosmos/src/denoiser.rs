//! The denoiser: rectified-flow preconditioning in σ space with conditioning-frame
//! replacement (spec §4). All of it runs in f32 whatever the net's compute dtype.
//!
//! With `t = σ/(1+σ)`: `c_in = c_skip = 1 − t`, `c_out = −t`, `c_noise = t`;
//! `x_net = m·g + (1−m)·(c_in·x_σ)`, `τ = (1−μ)·t` per frame (μ = mean of m over C, H, W),
//! `x0 = m·g + (1−m)·(c_skip·x_σ + c_out·F)`.
//!
//! [`Denoiser`] is itself a [`SplitDit`] from `(x_σ, σ)` to x0, so the runtime can run the
//! layer segments between [`Denoiser::precondition`] and [`Denoiser::finish`].

use std::ops::Range;

use candle_core::{DType, Result, Tensor};
use wamachine_core::{Hidden, SplitDit};

use crate::libero::Layout;
use crate::net::{Condition, CosmosDit, DitInput, StepContext};

/// The sampler state handed to the denoiser: `x_σ` `[B, C, T, H, W]` and σ `[B]` (both cast to
/// f32, as the official sampler casts its float64 state for every call).
#[derive(Clone, Debug)]
pub struct NoisyLatent {
    pub x: Tensor,
    pub sigma: Tensor,
}

impl NoisyLatent {
    /// One σ for every sample of the batch, rounded to f32.
    pub fn new(x: Tensor, sigma: f64) -> Result<Self> {
        let b = x.dim(0)?;
        let sigma = Tensor::full(sigma as f32, b, x.device())?;
        Ok(Self { x, sigma })
    }
}

/// The denoiser's replan condition: the net's [`Condition`] plus the clean conditioning
/// latents `g` and the condition mask `m` (f32).
#[derive(Clone, Debug)]
pub struct DenoiserCondition {
    dit: Condition,
    clean_latents: Tensor,
    mask: Tensor,
}

impl DenoiserCondition {
    pub fn dit(&self) -> &Condition {
        &self.dit
    }

    /// `g` `[B, C, T, H, W]` (only the conditioning frames matter).
    pub fn clean_latents(&self) -> &Tensor {
        &self.clean_latents
    }

    /// `m` `[B, 1, T, H, W]`.
    pub fn condition_mask(&self) -> &Tensor {
        &self.mask
    }

    /// The same condition with new conditioning latents (Observation Rebinding): the text
    /// keys/values, masks and RoPE table are reused.
    pub fn rebind(&self, clean_latents: &Tensor) -> Result<Self> {
        if clean_latents.dims() != self.clean_latents.dims() {
            candle_core::bail!(
                "rebind: latents {:?}, the condition holds {:?}",
                clean_latents.dims(),
                self.clean_latents.dims()
            );
        }
        Ok(Self { dit: self.dit.clone(), clean_latents: clean_latents.to_dtype(DType::F32)?, mask: self.mask.clone() })
    }
}

/// The preconditioning of one call (f32): `x_σ` and the per-sample coefficients
/// `[B, 1, 1, 1, 1]`.
#[derive(Clone, Debug)]
pub struct Preconditioning {
    x_sigma: Tensor,
    c_skip: Tensor,
    c_out: Tensor,
}

/// Context of a denoiser forward: the net's [`StepContext`] and the [`Preconditioning`].
#[derive(Clone, Debug)]
pub struct DenoiserContext {
    pub dit: StepContext,
    pub pre: Preconditioning,
}

/// `x0 = D(x_σ, σ)` around a [`CosmosDit`].
#[derive(Clone, Debug)]
pub struct Denoiser {
    dit: CosmosDit,
}

impl Denoiser {
    pub fn new(dit: CosmosDit) -> Self {
        Self { dit }
    }

    pub fn dit(&self) -> &CosmosDit {
        &self.dit
    }

    pub fn layout(&self) -> &Layout {
        &self.dit.config().layout
    }

    /// The condition of a replan: text `[B, M, Dc]`, clean latents `g` `[B, C, T, H, W]`
    /// (e.g. with the proprio injected), the config layout's condition mask, and the padding
    /// mask (`None` = zeros).
    pub fn prepare(
        &self,
        text: &Tensor,
        clean_latents: &Tensor,
        padding_mask: Option<&Tensor>,
    ) -> Result<DenoiserCondition> {
        let mask = self.layout().condition_mask(clean_latents.dim(0)?, self.dit.device())?;
        self.prepare_with_mask(text, clean_latents, &mask, padding_mask)
    }

    /// [`Denoiser::prepare`] with an explicit condition mask `[B, 1, T, H, W]`.
    pub fn prepare_with_mask(
        &self,
        text: &Tensor,
        clean_latents: &Tensor,
        condition_mask: &Tensor,
        padding_mask: Option<&Tensor>,
    ) -> Result<DenoiserCondition> {
        let (b, _, t, h, w) = clean_latents.dims5()?;
        if condition_mask.dims() != [b, 1, t, h, w] {
            candle_core::bail!(
                "condition mask {:?} does not match latents {:?}",
                condition_mask.dims(),
                clean_latents.dims()
            );
        }
        Ok(DenoiserCondition {
            dit: self.dit.prepare(text, condition_mask, padding_mask)?,
            clean_latents: clean_latents.to_dtype(DType::F32)?,
            mask: condition_mask.to_dtype(DType::F32)?,
        })
    }

    /// spec §4 steps 1–2: the net input and per-frame timesteps of a call, and its
    /// coefficients.
    pub fn precondition(&self, noisy: &NoisyLatent, cond: &DenoiserCondition) -> Result<(DitInput, Preconditioning)> {
        let x = noisy.x.to_dtype(DType::F32)?;
        let (b, _, t, _, _) = x.dims5()?;
        if x.dims() != cond.clean_latents.dims() {
            candle_core::bail!("latent {:?} does not match the condition's {:?}", x.dims(), cond.clean_latents.dims());
        }
        if noisy.sigma.dims() != [b] {
            candle_core::bail!("sigma {:?} is not [{b}]", noisy.sigma.dims());
        }
        let sigma = noisy.sigma.to_dtype(DType::F32)?;
        let t_rf = (&sigma / (&sigma + 1.0)?)?; // t = σ/(1+σ)
        let c_in = t_rf.affine(-1.0, 1.0)?.reshape((b, 1, 1, 1, 1))?; // c_in = c_skip = 1 − t
        let c_out = t_rf.neg()?.reshape((b, 1, 1, 1, 1))?;
        let m = &cond.mask;
        let keep = m.affine(-1.0, 1.0)?;
        let x_net = (m.broadcast_mul(&cond.clean_latents)? + keep.broadcast_mul(&x.broadcast_mul(&c_in)?)?)?;
        // τ = μ·c_noise(0) + (1−μ)·t with c_noise(0) = 0
        let mu = m.mean_keepdim(4)?.mean_keepdim(3)?.reshape((b, t))?;
        let timesteps = mu.affine(-1.0, 1.0)?.broadcast_mul(&t_rf.unsqueeze(1)?)?;
        Ok((DitInput { x: x_net, timesteps }, Preconditioning { x_sigma: x, c_skip: c_in, c_out }))
    }

    /// spec §4 step 4: `x0 = c_skip·x_σ + c_out·F`, conditioning frames replaced by `g`.
    pub fn finish(&self, f: &Tensor, pre: &Preconditioning, cond: &DenoiserCondition) -> Result<Tensor> {
        let x0 = (pre.x_sigma.broadcast_mul(&pre.c_skip)? + f.to_dtype(DType::F32)?.broadcast_mul(&pre.c_out)?)?;
        let m = &cond.mask;
        m.broadcast_mul(&cond.clean_latents)? + m.affine(-1.0, 1.0)?.broadcast_mul(&x0)?
    }

    /// One denoiser call (the monolithic [`SplitDit::forward`]).
    pub fn denoise(&self, noisy: &NoisyLatent, cond: &DenoiserCondition) -> Result<Tensor> {
        self.forward(noisy, cond)
    }
}

/// The ε prediction `(x_σ − x0)/σ` of a denoiser output (not used by the sampler).
pub fn eps_from_x0(noisy: &NoisyLatent, x0: &Tensor) -> Result<Tensor> {
    let b = noisy.x.dim(0)?;
    let sigma = noisy.sigma.to_dtype(DType::F32)?.reshape((b, 1, 1, 1, 1))?;
    (noisy.x.to_dtype(DType::F32)? - x0)?.broadcast_div(&sigma)
}

impl SplitDit for Denoiser {
    type Input = NoisyLatent;
    type Condition = DenoiserCondition;
    type Context = DenoiserContext;
    type Output = Tensor;

    fn num_layers(&self) -> usize {
        self.dit.num_layers()
    }

    fn embed(&self, noisy: &NoisyLatent, cond: &DenoiserCondition) -> Result<(Hidden, DenoiserContext)> {
        let (input, pre) = self.precondition(noisy, cond)?;
        let (h, dit) = self.dit.embed(&input, &cond.dit)?;
        Ok((h, DenoiserContext { dit, pre }))
    }

    fn blocks(
        &self,
        h: Hidden,
        layers: Range<usize>,
        ctx: &DenoiserContext,
        cond: &DenoiserCondition,
    ) -> Result<Hidden> {
        self.dit.blocks(h, layers, &ctx.dit, &cond.dit)
    }

    fn output(&self, h: Hidden, ctx: &DenoiserContext, cond: &DenoiserCondition) -> Result<Tensor> {
        let f = self.dit.output(h, &ctx.dit, &cond.dit)?;
        self.finish(&f, &ctx.pre, cond)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use candle_core::Device;
    use wamachine_core::checkpoint::RandomBackend;

    fn tiny() -> Denoiser {
        let mut cfg = Config {
            model_channels: 24,
            num_heads: 2,
            num_blocks: 1,
            adaln_lora_dim: 4,
            crossattn_emb_channels: 8,
            ..Config::libero_2b()
        };
        cfg.layout = Layout {
            latent_frames: 2,
            latent_height: 2,
            latent_width: 2,
            conditioning_frames: 1,
            proprio_frame: None,
            wrist_frame: None,
            primary_frame: None,
            future_proprio_frame: None,
            future_wrist_frame: None,
            future_primary_frame: None,
            action_frame: 1,
            value_frame: None,
            action_chunk: 1,
            action_dim: 1,
            proprio_dim: 1,
        };
        Denoiser::new(CosmosDit::new(&cfg, RandomBackend::new(3).var_builder(DType::F32, &Device::Cpu)).unwrap())
    }

    /// σ = 1 → t = ½: c_in = c_skip = ½, c_out = −½; frame 0 (conditioning) gets g and τ = 0.
    #[test]
    fn rectified_flow_coefficients_and_replacement() {
        let d = &Device::Cpu;
        let den = tiny();
        let g = Tensor::full(7f32, (1, 16, 2, 2, 2), d).unwrap();
        let text = Tensor::zeros((1, 3, 8), DType::F32, d).unwrap();
        let cond = den.prepare(&text, &g, None).unwrap();
        let x = Tensor::full(4f32, (1, 16, 2, 2, 2), d).unwrap();
        let noisy = NoisyLatent::new(x, 1.0).unwrap();
        let (input, pre) = den.precondition(&noisy, &cond).unwrap();
        let frames = |t: &Tensor| {
            t.mean_keepdim(4)
                .unwrap()
                .mean_keepdim(3)
                .unwrap()
                .mean_keepdim(1)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(frames(&input.x), vec![7.0, 2.0]);
        assert_eq!(input.timesteps.to_vec2::<f32>().unwrap(), vec![vec![0.0, 0.5]]);
        let f = Tensor::full(2f32, (1, 16, 2, 2, 2), d).unwrap();
        let x0 = den.finish(&f, &pre, &cond).unwrap();
        // x0 = ½·4 − ½·2 = 1 on the generated frame, g on the conditioning frame
        assert_eq!(frames(&x0), vec![7.0, 1.0]);
        assert_eq!(frames(&eps_from_x0(&noisy, &x0).unwrap()), vec![-3.0, 3.0]);
        // the whole call keeps the conditioning frame exactly
        let out = den.denoise(&noisy, &cond).unwrap();
        assert_eq!(out.narrow(2, 0, 1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![7.0; 64]);
    }
}
