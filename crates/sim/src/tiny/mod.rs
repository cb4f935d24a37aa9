//! The tiny trained model: a small instance of the Cosmos Policy architecture
//! (`wamachine-cosmos`: the same DiT, rectified-flow denoiser in σ space, RES sampler and
//! LIBERO frame layout) trained by our own candle code on the reacher task.
//!
//! - [`TinySpec`]: the architecture size and the latent layout built from the task;
//! - [`latent`]: "latents" are patchified pixels (space-to-depth, no VAE), plus the Cosmos
//!   latent injection of proprio / actions / value;
//! - [`train`]: demonstrations → AdamW on the denoiser's x0 loss;
//! - [`policy`]: the trained model as a task [`crate::Policy`] (the native 5-call sampler);
//! - [`runtime`]: the trained model under the stateful runtime (the Cosmos adapter + ψ).

pub mod eval;
pub mod latent;
pub mod policy;
pub mod runtime;
pub mod spec;
pub mod train;

pub use latent::LatentCodec;
pub use policy::TinyPolicy;
pub use runtime::TinyModel;
pub use spec::TinySpec;
pub use train::{read_train_log, train, LossPoint, TrainConfig, TrainReport, SHIPPED_STAGES};
