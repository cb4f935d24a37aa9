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
use crate::resume::{EncodeState, FeatCache};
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
        self.check_video("encode", video)?;
        let x = self.encoder_input(video, trace)?;
        let features = self.encoder.forward(&x, trace)?;
        self.latent(&features, trace)
    }

    /// The latents of `video` `[B, 3, 1 + 4k, H, W]`, equal to [`encode`](Self::encode), and
    /// the causal state after its frames, from which [`encode_resume`](Self::encode_resume)
    /// encodes the frames that follow (spec §8). For a video whose first frames are the same
    /// at every call: Cosmos Policy's blank frame and blank proprio slot. (Fast-WAM and Motus
    /// encode one current frame per observation: they have no constant prefix to keep.)
    pub fn encode_prefix(&self, video: &Tensor) -> Result<(Tensor, EncodeState)> {
        self.check_video("encode_prefix", video)?;
        let (b, _, t, h, w) = video.dims5()?;
        let mut cache = FeatCache::first();
        let latent = self.encode_cached(video, &mut cache)?;
        let state =
            EncodeState { cfg: self.cfg.clone(), dtype: self.dtype, tails: cache.finish()?, frames: t, bhw: (b, h, w) };
        Ok((latent, state))
    }

    /// The latents of `rest` `[B, 3, 4j, H, W]` (j ≥ 1), the frames after those `state` was
    /// left by, and the state after them: `encode_resume(encode_prefix(p).1, r).0` equals the
    /// last `4j/s_t` latent frames of `encode(p ++ r)` (spec §8). `rest` must have the
    /// prefix's batch, height and width, and `state` must come from this config and dtype.
    pub fn encode_resume(&self, state: &EncodeState, rest: &Tensor) -> Result<(Tensor, EncodeState)> {
        let (b, c, t, h, w) = rest.dims5()?;
        let (pb, ph, pw) = state.bhw;
        if c != 3 || t == 0 || !t.is_multiple_of(ENCODE_CHUNK) || (b, h, w) != (pb, ph, pw) {
            candle_core::bail!(
                "encode_resume: expected the frames after the prefix, [{pb}, 3, {ENCODE_CHUNK}j, {ph}, {pw}] with j ≥ 1, got {:?}",
                rest.dims()
            )
        }
        if state.cfg != self.cfg || state.dtype != self.dtype {
            candle_core::bail!(
                "encode_resume: the state comes from another VAE ({:?}, {:?}; this one {:?}, {:?})",
                state.cfg.version,
                state.dtype,
                self.cfg.version,
                self.dtype
            )
        }
        let mut cache = FeatCache::after(&state.tails);
        let latent = self.encode_cached(rest, &mut cache)?;
        let next = EncodeState {
            cfg: self.cfg.clone(),
            dtype: self.dtype,
            tails: cache.finish()?,
            frames: state.frames + t,
            bhw: state.bhw,
        };
        Ok((latent, next))
    }

    /// `video` must be `[B, 3, 1 + 4k, H, W]` with `H`, `W` multiples of the spatial stride.
    fn check_video(&self, call: &str, video: &Tensor) -> Result<()> {
        let (_, c, t, h, w) = video.dims5()?;
        let s = self.cfg.spatial_stride();
        if c != 3 || t % ENCODE_CHUNK != 1 || !h.is_multiple_of(s) || !w.is_multiple_of(s) {
            candle_core::bail!(
                "{call}: expected a video [B, 3, 1 + {ENCODE_CHUNK}k, H, W] with H, W multiples of {s}, got {:?}",
                video.dims()
            )
        }
        Ok(())
    }

    /// The encoder's frame-major input: the video in the weights' dtype, patchified (Wan2.2).
    fn encoder_input(&self, video: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        let x = to_frames(&video.to_dtype(self.dtype)?)?;
        if self.cfg.version == Version::Wan22 {
            let x = patchify(&x, self.cfg.patch_size())?;
            trace.record_frames("enc.patchify", &x)?;
            return Ok(x);
        }
        Ok(x)
    }

    /// The encoder through `cache` (spec §8), then the latent.
    fn encode_cached(&self, video: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        let x = self.encoder_input(video, &mut Trace::off())?;
        let features = self.encoder.forward_cached(&x, cache)?;
        self.latent(&features, &mut Trace::off())
    }

    /// Encoder features → moments → the normalised posterior mean `[B, z, T', h, w]`.
    fn latent(&self, features: &Tensor, trace: &mut Trace) -> Result<Tensor> {
        let moments = to_official(&self.conv1.forward(features)?)?;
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
