//! The tiny trained model: a small instance of the Cosmos Policy architecture
//! (`wamachine-cosmos`: the same DiT, rectified-flow denoiser in σ space, RES sampler and
//! LIBERO frame layout) trained by our own candle code on the reacher task, run on the road
//! (`wamachine-policy`) like every model: its encoder is the block-DCT pixel code
//! ([`wamachine_policy::dct`]) instead of a VAE, its instruction encoder the goal's one-hot
//! context ([`GoalText`]).
//!
//! - [`TinySpec`]: the architecture size and the latent layout built from the task;
//! - [`train`]: demonstrations → AdamW on the denoiser's x0 loss;
//! - [`model`]: the model folder (`models/tiny`) loaded as a [`wamachine_policy::WamPolicy`];
//! - [`eval`]: closed-loop evaluation per mode on the task.

pub mod eval;
pub mod model;
pub mod spec;
pub mod train;

pub use model::{GoalText, ModelFile, TinyModel};
pub use spec::TinySpec;
pub use train::{read_train_log, train, LossPoint, TrainConfig, TrainReport, SHIPPED_STAGES};
