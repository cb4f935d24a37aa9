//! A trained Fast-WAM model folder on the road: `config.json` (the task, the size, the latent
//! statistics) and `weights.safetensors` (official Fast-WAM key names, loaded strictly) → the
//! Fast-WAM adapter with the block-DCT code of the two cameras side by side, the goal's one-hot
//! context as its text ([`GoalText`]) and a profile → a [`WamPolicy`].
//!
//! Frames, state and actions as the tiny model's ([`crate::tiny::model`]): renders in [0, 1],
//! the proprio in [−1, 1], velocity commands in [−1, 1] (no dataset statistics). The policy
//! returns the whole `action_horizon` chunk; the task executes its first `task.chunk`.

use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};
use wamachine_fastwam::FastWam;
use wamachine_policy::dct::{DctImageCode, LatentStats};
use wamachine_policy::{FastWamAdapter, FastWamCode, FastWamEncoder, Policy, PolicyError, WamPolicy};
use wamachine_stateful::Profile;

use crate::config::TaskConfig;
use crate::fastwam::spec::FastWamSpec;
use crate::folder::ModelFolder;
use crate::tiny::eval::TrainedModel;
use crate::tiny::GoalText;
use crate::trainer::TrainerSpec;

/// `config.json` of a Fast-WAM model folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FastWamFile {
    pub task: TaskConfig,
    pub fastwam: FastWamSpec,
    /// Standardisation of the image latents (fitted on the training frames).
    pub stats: LatentStats,
}

impl ModelFolder for FastWamFile {
    fn check(&self) -> Result<(), String> {
        self.fastwam.validate(&self.task)
    }
}

/// A loaded model: the Fast-WAM weights, its DCT code and its file.
#[derive(Clone)]
pub struct FastWamModel {
    model: FastWam,
    code: Arc<DctImageCode>,
    file: FastWamFile,
}

impl FastWamModel {
    pub fn new(model: FastWam, file: FastWamFile) -> Result<Self, PolicyError> {
        let code = file.fastwam.clip_layout().image_code(&file.task, file.stats.clone())?;
        Ok(Self { model, code: Arc::new(code), file })
    }

    /// Loads a model folder (`config.json` + `weights.safetensors`, strict official key set).
    pub fn load(dir: &Path, device: &Device) -> Result<Self, PolicyError> {
        let file = FastWamFile::read(dir)?;
        let cfg = file.fastwam.fastwam_config(&file.task);
        let weights = FastWamFile::weights(dir);
        let model = FastWam::load(&cfg, &weights, DType::F32, device)
            .map_err(|e| PolicyError::Usage(format!("{}: {e}", weights.display())))?;
        Self::new(model, file)
    }

    pub fn model(&self) -> &FastWam {
        &self.model
    }

    pub fn file(&self) -> &FastWamFile {
        &self.file
    }

    /// The Fast-WAM adapter on the road: both cameras through the DCT code, ψ the predicted
    /// frame at the next observation (after `task.chunk` executed actions).
    pub fn adapter(&self) -> Result<FastWamAdapter, PolicyError> {
        let s = self.file.task.image_size;
        let encoder = FastWamEncoder {
            code: FastWamCode::Dct(self.code.clone()),
            replan_steps: self.file.task.chunk,
            video_ratio: self.file.fastwam.frame_stride,
        };
        // the goal's one-hot text is keyed by the bare instruction
        FastWamAdapter::new(self.model.clone(), [3, s, s]).with_prompt_prefix("").with_encoder(encoder)
    }

    /// The model as a policy under `profile`; `seed` is the base seed of the noise.
    pub fn policy(&self, profile: Profile, seed: u64) -> Result<WamPolicy<FastWamAdapter>, PolicyError> {
        let text = GoalText::new(self.model.device().clone());
        Ok(WamPolicy::new(self.adapter()?, Box::new(text), profile, seed))
    }
}

impl TrainedModel for FastWamModel {
    fn task(&self) -> &TaskConfig {
        &self.file.task
    }

    fn size_label(&self) -> String {
        self.file.fastwam.size_label()
    }

    fn policy(&self, profile: Profile, seed: u64) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(FastWamModel::policy(self, profile, seed)?))
    }
}
