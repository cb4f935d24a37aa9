//! A trained model folder on the road: `config.json` (the task it was trained on, its size, the
//! latent statistics) and `weights.safetensors` (official Cosmos key names, loaded strictly) →
//! the Cosmos adapter with the block-DCT encoder, the goal instructions' one-hot context as its
//! text, and the folder's profile → a [`WamPolicy`].
//!
//! The frames it reads are the renders as they are (values in [0, 1], `primary` and `wrist`,
//! [`crate::SimEnv`]); its state is the task's proprio, already in [−1, 1]; its actions are the
//! velocity commands, in [−1, 1] (the world clips them).

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use wamachine_cosmos::{CosmosDit, Denoiser};
use wamachine_policy::dct::{DctCodec, LatentStats};
use wamachine_policy::{CosmosAdapter, CosmosEncoder, InstructionEncoder, PolicyError, WamPolicy};
use wamachine_stateful::Profile;

use crate::config::TaskConfig;
use crate::folder::ModelFolder;
use crate::tiny::spec::TinySpec;
use crate::world::{Goal, CONTEXT_DIM, CONTEXT_TOKENS};

/// `models/tiny/config.json`: the task the model was trained on and its size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelFile {
    pub task: TaskConfig,
    pub tiny: TinySpec,
    /// Standardisation of the image latents (fitted on the training images).
    pub stats: LatentStats,
}

impl ModelFolder for ModelFile {}

/// A loaded model: the denoiser, its DCT code and its file.
#[derive(Clone)]
pub struct TinyModel {
    denoiser: Denoiser,
    codec: DctCodec,
    file: ModelFile,
}

impl TinyModel {
    pub fn new(denoiser: Denoiser, file: ModelFile) -> Result<Self, PolicyError> {
        let cfg = denoiser.dit().config().clone();
        let t = &file.tiny;
        let codec = DctCodec::new(&cfg, t.block, t.dct_max_order, file.task.image_size, file.stats.clone())?;
        Ok(Self { denoiser, codec, file })
    }

    /// Loads a model folder (`config.json` + `weights.safetensors`, strict official key set).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        let file = ModelFile::read(dir)?;
        let cfg = file.tiny.cosmos_config(&file.task);
        let weights = ModelFile::weights(dir);
        let dit = CosmosDit::load(&cfg, &weights, DType::F32, device)
            .map_err(|e| PolicyError::Usage(format!("{}: {e}", weights.display())))?;
        Self::new(Denoiser::new(dit), file)
    }

    pub fn denoiser(&self) -> &Denoiser {
        &self.denoiser
    }

    pub fn codec(&self) -> &DctCodec {
        &self.codec
    }

    pub fn file(&self) -> &ModelFile {
        &self.file
    }

    /// The Cosmos adapter on the road: frames through the DCT code, no dataset statistics.
    pub fn adapter(&self) -> Result<CosmosAdapter, PolicyError> {
        let s = self.file.task.image_size;
        CosmosAdapter::new(self.denoiser.clone(), [3, s, s])
            .with_encoder(CosmosEncoder::Dct(Arc::new(self.codec.clone())))
    }

    /// The model as a policy under `profile`; `seed` is the base seed of the noise.
    pub fn policy(&self, profile: Profile, seed: u64) -> Result<WamPolicy<CosmosAdapter>, PolicyError> {
        let text = GoalText::new(self.denoiser.dit().device().clone());
        Ok(WamPolicy::new(self.adapter()?, Box::new(text), profile, seed))
    }
}

/// The reacher's instruction encoder: the instructed goal's fixed one-hot "text embedding"
/// `[1, CONTEXT_TOKENS, CONTEXT_DIM]` ([`Goal::context_tokens`]), standing in for T5.
pub struct GoalText {
    device: Device,
    encodes: usize,
}

impl GoalText {
    pub fn new(device: Device) -> Self {
        Self { device, encodes: 0 }
    }
}

impl InstructionEncoder for GoalText {
    fn embed(&mut self, prompt: &str) -> wamachine_policy::Result<Tensor> {
        let goal = Goal::ALL.into_iter().find(|g| g.instruction() == prompt).ok_or_else(|| {
            let known: Vec<&str> = Goal::ALL.iter().map(|g| g.instruction()).collect();
            PolicyError::Usage(format!("the reacher knows the instructions {known:?}, not {prompt:?}"))
        })?;
        self.encodes += 1;
        Ok(Tensor::from_vec(goal.context_tokens(), (1, CONTEXT_TOKENS, CONTEXT_DIM), &self.device)?)
    }

    fn encodes(&self) -> usize {
        self.encodes
    }
}
