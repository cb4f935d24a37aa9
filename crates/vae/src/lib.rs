//! wamachine-vae: the Wan2.1 VAE (Cosmos Policy: 16 latent channels, 4×8×8) and the Wan2.2
//! VAE (Fast-WAM, Motus: 48 channels, 4×16×16), encoder and decoder, in pure candle
//! (spec `docs/specs/wan-vae.md`).
//!
//! - [`Config`]: [`Config::wan21`], [`Config::wan22`], [`Config::from_golden_json`].
//! - [`WanVae`]: [`WanVae::load`] / [`WanVae::new`], [`WanVae::encode`] (video → normalised
//!   posterior mean), [`WanVae::decode`] (normalised latent → video in [−1, 1]),
//!   [`WanVae::normalize`] / [`WanVae::denormalize`], and the traced variants;
//!   [`WanVae::encode_prefix`] / [`WanVae::encode_resume`]: an encode that continues from the
//!   causal state ([`EncodeState`]) after its first frames, exactly (spec §8).
//! - [`verify()`]: the golden rows of `tests/golden/vae21` and `tests/golden/vae22`.
//!
//! Temporal processing: all frames run at once with the frame-0 rules of spec §4, which equal
//! the official chunked encode / decode with feature caches (a plain cache-less call would
//! not). candle has no conv3d: [`CausalConv3d`] is one conv2d (1×1 kernels: one matmul) over
//! all frames with the temporal taps stacked on the output channels, then a shifted sum.
//!
//! Layout: public tensors are `[B, C, T, H, W]`; the modules inside (and the stages of
//! [`Encoder::stages`] / [`Decoder::stages`]) work frame-major, `[B, T, C, H, W]`, so each
//! frame is a contiguous conv2d batch entry ([`to_frames`] / [`to_official`] convert).
mod blocks;
mod coder;
mod config;
mod conv;
mod norm;
mod rearrange;
mod resample;
mod resume;
mod trace;
mod vae;
mod verify;

pub use blocks::{AttentionBlock, ResidualBlock};
pub use coder::{Decoder, DownLevel, Encoder, Head, Layer, UpLevel};
pub use config::{Config, ConfigError, Version, ENCODE_CHUNK};
pub use conv::{CausalConv3d, Conv2d, TimeDownConv};
pub use norm::RmsNorm;
pub use rearrange::{patchify, unpatchify, AvgDown3d, DupUp3d};
pub use resample::Resample;
pub use resume::EncodeState;
pub use trace::Trace;
pub use vae::{to_frames, to_official, LoadError, WanVae};
pub use verify::{load_golden, verify};
