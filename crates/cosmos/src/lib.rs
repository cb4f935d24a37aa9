//! wamachine-cosmos: Cosmos Policy (NVIDIA Cosmos-Predict2-2B Video2World fine-tuned for LIBERO)
//! — the DiT, its rectified-flow denoiser, the RES sampler glue and the LIBERO latent layout,
//! per `docs/specs/cosmos-policy.md`.
//!
//! - [`Config`]: [`Config::libero_2b`], [`Config::from_golden_json`], the `[model]` table of
//!   `models/cosmos.toml`; the [`Layout`] of the latent frames is part of it.
//! - [`CosmosDit`] ([`net`]): the network, a [`SplitDit`](wamachine_core::SplitDit) over
//!   [`DitInput`] with the per-replan [`Condition`] from [`CosmosDit::prepare`] (text K/V of
//!   every block, mask channels, RoPE table) and the per-forward [`StepContext`] (time
//!   embedding). Loaded strictly from the official checkpoint by [`CosmosDit::load`].
//! - [`Denoiser`]: `(x_σ, σ) → x0`, also a `SplitDit`, with [`DenoiserCondition`] (adds the clean
//!   conditioning latents); [`Denoiser::precondition`] / [`Denoiser::finish`] are its halves.
//! - [`sampler`]: the native 5-call replan on `wamachine-solver`'s RES multistep, and the
//!   official initial noise.
//! - [`libero`]: condition mask, latent injection, action / value / proprio readout, min/max
//!   (un)normalisation.
//! - [`verify()`]: the golden rows of `tests/golden/cosmos`.

pub mod config;
pub mod denoiser;
pub mod libero;
pub mod net;
pub mod sampler;
pub mod verify;

pub use config::{Config, ConfigError, RopeBuffers, RopeSplit, SamplerConfig};
pub use denoiser::{Denoiser, DenoiserCondition, DenoiserContext, NoisyLatent, Preconditioning};
pub use libero::{Layout, MinMax};
pub use net::{Condition, CosmosDit, DitInput, LoadError, StepContext, TimeEmbedding};
pub use verify::verify;
