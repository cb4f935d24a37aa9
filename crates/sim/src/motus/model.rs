//! A trained Motus model folder on the road: `config.json` (the task, the size, the latent
//! statistics) and `weights.safetensors` (official Motus denoiser key names, loaded strictly; no
//! VLM part) → the Motus adapter on its block-DCT road (the two cameras side by side, the frozen
//! projection standing in for Qwen3-VL, drawn from the spec's seed), the goal's one-hot context
//! as its text ([`GoalText`]) and a profile → a [`WamPolicy`].
//!
//! Frames, state and actions as the tiny model's ([`crate::tiny::model`]): renders in [0, 1],
//! the proprio in [−1, 1], velocity commands in [−1, 1] (no dataset statistics). The policy
//! returns the whole `action_horizon` chunk; the task executes its first `task.chunk`.

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};
use wamachine_motus::Motus;
use wamachine_policy::dct::{DctImageCode, LatentStats};
use wamachine_policy::{LatentVlm, MotusAdapter, MotusDct, Policy, PolicyError, WamPolicy};
use wamachine_stateful::Profile;

use crate::config::TaskConfig;
use crate::folder::ModelFolder;
use crate::motus::spec::MotusSpec;
use crate::tiny::eval::TrainedModel;
use crate::tiny::GoalText;
use crate::trainer::TrainerSpec;
use crate::world::CONTEXT_TOKENS;

/// `config.json` of a Motus model folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotusFile {
    pub task: TaskConfig,
    pub motus: MotusSpec,
    /// Standardisation of the image latents (fitted on the training frames).
    pub stats: LatentStats,
}

impl ModelFolder for MotusFile {
    fn check(&self) -> Result<(), String> {
        self.motus.validate(&self.task)
    }
}

/// A loaded model: the Motus weights, its DCT code, its VLM stand-in and its file.
#[derive(Clone)]
pub struct MotusModel {
    model: Motus,
    code: Arc<DctImageCode>,
    vlm: Arc<LatentVlm>,
    file: MotusFile,
}

impl MotusModel {
    pub fn new(model: Motus, file: MotusFile) -> Result<Self, PolicyError> {
        let code = file.motus.clip_layout().image_code(&file.task, file.stats.clone())?;
        let vlm = file.motus.latent_vlm(&file.task, model.device())?;
        Ok(Self { model, code: Arc::new(code), vlm: Arc::new(vlm), file })
    }

    /// Loads a model folder (`config.json` + `weights.safetensors`, strict denoiser key set).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        let file = MotusFile::read(dir)?;
        let weights = MotusFile::weights(dir);
        let model = wamachine_motus::load_denoiser(&file.motus.motus_config(), &weights, DType::F32, device)
            .map_err(|e| PolicyError::Usage(format!("{}: {e}", weights.display())))?;
        Self::new(model, file)
    }

    pub fn model(&self) -> &Motus {
        &self.model
    }

    /// The frozen projection standing in for Qwen3-VL.
    pub fn vlm(&self) -> &LatentVlm {
        &self.vlm
    }

    pub fn file(&self) -> &MotusFile {
        &self.file
    }

    /// The Motus adapter on the road: both cameras through the DCT code, ψ the predicted frame
    /// at the next observation (after `task.chunk` executed actions).
    pub fn adapter(&self) -> Result<MotusAdapter, PolicyError> {
        let (task, spec) = (&self.file.task, &self.file.motus);
        let s = task.image_size;
        let vlm_tokens = CONTEXT_TOKENS + self.vlm.image_tokens()?;
        let dct = MotusDct {
            code: self.code.clone(),
            vlm: self.vlm.clone(),
            replan_steps: task.chunk,
            video_ratio: spec.frame_stride,
        };
        // the goal's one-hot text is keyed by the bare instruction
        MotusAdapter::new(self.model.clone(), spec.clip_layout().latent_grid(task), vlm_tokens, [3, s, s])
            .with_prompt_prefix("")
            .with_dct(dct)
    }

    /// The model as a policy under `profile`; `seed` is the base seed of the noise.
    pub fn policy(&self, profile: Profile, seed: u64) -> Result<WamPolicy<MotusAdapter>, PolicyError> {
        let text = GoalText::new(self.model.device().clone());
        Ok(WamPolicy::new(self.adapter()?, Box::new(text), profile, seed))
    }
}

impl TrainedModel for MotusModel {
    fn task(&self) -> &TaskConfig {
        &self.file.task
    }

    fn size_label(&self) -> String {
        self.file.motus.size_label()
    }

    fn policy(&self, profile: Profile, seed: u64) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(MotusModel::policy(self, profile, seed)?))
    }
}
