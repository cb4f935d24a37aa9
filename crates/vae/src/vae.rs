//! [`WanVae`]: the top-level `WanVAE_` (encoder, `conv1`, `conv2`, decoder) with the latent
//! normalisation of the official `encode` / `decode` (spec §3.3) and the all-at-once temporal
//! processing of spec §4.

use std::path::Path;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, KeyMap};

use crate::coder::{Decoder, Encoder};
use crate::config::{Config, ConfigError, Version, ENCODE_CHUNK};
use crate::conv::CausalConv3d;
use crate::rearrange::{patchify, unpatchify};
use crate::trace::Trace;

/// Why a VAE could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
}

/// Official layout `[B, C, T, H, W]` → the frame-major `[B, T, C, H, W]` used inside.
pub fn to_frames(x: &Tensor) -> Result<Tensor> {
    x.permute((0, 2, 1, 3, 4))?.contiguous()
}

/// Frame-major `[B, T, C, H, W]` → official layout `[B, C, T, H, W]` (contiguous).
pub fn to_official(x: &Tensor) -> Result<Tensor> {
    x.permute((0, 2, 1, 3, 4))?.contiguous()
}

/// A Wan2.1 or Wan2.2 video VAE.
///
/// Videos are `[B, 3, T, H, W]` in [−1, 1] with `T = 1 + 4k` and `H`, `W` multiples of the
/// spatial stride (8 / 16 released); latents are `[B, z_dim, 1 + k, H/s, W/s]`, normalised
/// per channel. All frames run at once with the frame-0 rules of spec §4, which reproduce the
/// official chunked `encode` / `decode` (frame 0 alone, then chunks of 4 frames / one latent
/// frame each, with feature caches).
///
/// Precision: the weights (and convolutions, SiLU, residual sums) run in the `VarBuilder`'s
/// dtype; the RMS norms, the attention softmax and the latent normalisation always run in f32,
/// and inputs / outputs are f32. f32 is the reference path, bf16 the speed path (convolution
/// inputs are normalised activations, so bf16 is safe there).
pub struct WanVae {
    cfg: Config,
    dtype: DType,
    encoder: Encoder,
    /// 1×1×1, `2z → 2z`: encoder features → moments.
    conv1: CausalConv3d,
    /// 1×1×1, `z → z`: denormalised latent → decoder input.
    conv2: CausalConv3d,
    decoder: Decoder,
    /// `mean_c` and `1/std_c` as f32 `[z, 1, 1, 1]`.
    mean: Tensor,
    inv_std: Tensor,
}

impl WanVae {
    /// Builds the model of `cfg` from `vb` (keys `encoder.*`, `conv1.*`, `conv2.*`,
    /// `decoder.*` — the flat state dict of the released `.pth`).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let z = cfg.z_dim;
        let table = |v: &[f32]| Tensor::from_slice(v, (z, 1, 1, 1), vb.device());
        let inv_std: Vec<f32> = cfg.latent_std.iter().map(|s| 1.0 / s).collect();
        Ok(Self {
            cfg: cfg.clone(),
            dtype: vb.dtype(),
            encoder: Encoder::new(cfg, vb.pp("encoder"))?,
            conv1: CausalConv3d::new(2 * z, 2 * z, 1, 1, 0, vb.pp("conv1"))?,
            conv2: CausalConv3d::new(z, z, 1, 1, 0, vb.pp("conv2"))?,
            decoder: Decoder::new(cfg, vb.pp("decoder"))?,
            mean: table(&cfg.latent_mean)?,
            inv_std: table(&inv_std)?,
        })
    }

    /// Loads the flat state dict at `path` (`.pth` pickle or safetensors) strictly: every
    /// missing, mis-shaped or unexpected key is reported.
    pub fn load(
        cfg: &Config,
        path: impl AsRef<Path>,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        cfg.validate()?;
        let ckpt = Checkpoint::open(path)?.map(&KeyMap::new())?;
        Ok(build_strict(&ckpt, dtype, device, |vb| Self::new(cfg, vb))?)
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The dtype of the weights and convolutions.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn encoder(&self) -> &Encoder {
        &self.encoder
    }

    pub fn decoder(&self) -> &Decoder {
        &self.decoder
    }

    /// The top-level `conv1` (encoder features → moments), on frame-major tensors.
    pub fn conv1(&self) -> &CausalConv3d {
        &self.conv1
    }

    /// The top-level `conv2` (denormalised latent → decoder), on frame-major tensors.
    pub fn conv2(&self) -> &CausalConv3d {
        &self.conv2
    }

    /// `z = (μ − mean_c) · (1/std_c)` on `[B, z, T, h, w]`, in f32 (the official `encode`).
    pub fn normalize(&self, mu: &Tensor) -> Result<Tensor> {
        mu.to_dtype(DType::F32)?.broadcast_sub(&self.mean)?.broadcast_mul(&self.inv_std)
    }

    /// `μ = z / (1/std_c) + mean_c` on `[B, z, T, h, w]`, in f32 (the official `decode`).
    pub fn denormalize(&self, z: &Tensor) -> Result<Tensor> {
        z.to_dtype(DType::F32)?.broadcast_div(&self.inv_std)?.broadcast_add(&self.mean)
    }

    /// The normalised latent of `video` `[B, 3, 1 + 4k, H, W]`: the deterministic posterior
    /// mean, `[B, z_dim, 1 + k, H/s, W/s]` f32.
    pub fn encode(&self, video: &Tensor) -> Result<Tensor> {
        self.encode_traced(video, &mut Trace::off())
    }

    /// [`encode`](Self::encode), recording every stage into `trace`.
    pub fn encode_traced(&self, video: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        let (_, c, t, h, w) = video.dims5()?;
        let s = self.cfg.spatial_stride();
        if c != 3 || t % ENCODE_CHUNK != 1 || !h.is_multiple_of(s) || !w.is_multiple_of(s) {
            candle_core::bail!(
                "encode: expected a video [B, 3, 1 + {ENCODE_CHUNK}k, H, W] with H, W multiples of {s}, got {:?}",
                video.dims()
            )
        }
        let mut x = to_frames(&video.to_dtype(self.dtype)?)?;
        if self.cfg.version == Version::Wan22 {
            x = patchify(&x, self.cfg.patch_size())?;
            trace.record_frames("enc.patchify", &x)?;
        }
        let features = self.encoder.forward(&x, trace)?;
        let moments = to_official(&self.conv1.forward(&features)?)?;
        trace.record("enc.moments", &moments);
        // spec §3.3: the first half of the moments is the posterior mean
        let z = self.cfg.z_dim;
        let mu = moments.narrow(1, 0, z)?;
        trace.record("enc.mu", &mu);
        trace.record("enc.logvar", &moments.narrow(1, z, z)?);
        let latent = self.normalize(&mu)?;
        trace.record("z", &latent);
        Ok(latent)
    }

    /// The video `[B, 3, 1 + s_t(T'−1), h·s, w·s]` of the normalised latent `z`
    /// `[B, z_dim, T', h, w]`, clamped to [−1, 1] (what the `Wan2_x_VAE` wrappers return), f32.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        self.decode_traced(z, &mut Trace::off())
    }

    /// [`decode`](Self::decode), recording every stage (`dec.out` is the unclamped output).
    pub fn decode_traced(&self, z: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        let (_, c, _, _, _) = z.dims5()?;
        if c != self.cfg.z_dim {
            candle_core::bail!("decode: expected a latent [B, {}, T, h, w], got {:?}", self.cfg.z_dim, z.dims())
        }
        let mu = self.denormalize(z)?;
        trace.record("dec.z_denorm", &mu);
        let x = self.conv2.forward(&to_frames(&mu.to_dtype(self.dtype)?)?)?;
        trace.record_frames("dec.conv2", &x)?;
        let mut x = self.decoder.forward(&x, trace)?;
        if self.cfg.version == Version::Wan22 {
            x = unpatchify(&x, self.cfg.patch_size())?;
        }
        let out = to_official(&x.to_dtype(DType::F32)?)?;
        trace.record("dec.out", &out);
        let clamped = out.clamp(-1f32, 1f32)?;
        trace.record("dec.out_clamped", &clamped);
        Ok(clamped)
    }
}
