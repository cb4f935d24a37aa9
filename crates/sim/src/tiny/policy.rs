//! The trained tiny model as a task [`Policy`]: one native Cosmos replan (5 denoiser calls,
//! RES 2ab on the Karras schedule) per chunk, actions read from the action frame.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use wamachine_cosmos::{sampler, Config, CosmosDit, Denoiser};
use wamachine_solver::ResMultistep;

use crate::config::TaskConfig;
use crate::policy::{Policy, PolicyError};
use crate::tiny::latent::{LatentCodec, LatentStats};
use crate::tiny::spec::TinySpec;
use crate::world::{mix, Action, EpisodeSpec, Observation, World, CONTEXT_DIM, CONTEXT_TOKENS};

/// `models/tiny/config.json`: the task the model was trained on and its size.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelFile {
    pub task: TaskConfig,
    pub tiny: TinySpec,
    /// Standardisation of the image latents (fitted on the training images).
    pub stats: LatentStats,
}

impl ModelFile {
    pub fn read(dir: &Path) -> Result<Self, PolicyError> {
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?)
    }
}

/// The weights file of a model folder.
pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join("weights.safetensors")
}

/// The tiny model driving the task with the native sampler.
pub struct TinyPolicy {
    denoiser: Denoiser,
    codec: LatentCodec,
    solver: ResMultistep,
    device: Device,
    episode_seed: u64,
    replan: u64,
}

impl TinyPolicy {
    pub fn new(denoiser: Denoiser, file: &ModelFile) -> Result<Self, PolicyError> {
        let cfg = denoiser.dit().config().clone();
        let solver = sampler::solver(&cfg.sampler)?;
        let device = denoiser.dit().device().clone();
        let codec = LatentCodec::new(&cfg, &file.tiny, file.task.image_size, file.stats.clone());
        Ok(Self { codec, denoiser, solver, device, episode_seed: 0, replan: 0 })
    }

    /// Loads `dir/config.json` and `dir/weights.safetensors` (strictly, official key names).
    pub fn load(dir: &Path, device: &Device) -> Result<(Self, ModelFile), PolicyError> {
        let file = ModelFile::read(dir)?;
        let cfg: Config = file.tiny.cosmos_config(&file.task);
        let dit = CosmosDit::load(&cfg, weights_path(dir), DType::F32, device)?;
        Ok((Self::new(Denoiser::new(dit), &file)?, file))
    }

    pub fn denoiser(&self) -> &Denoiser {
        &self.denoiser
    }

    /// The noise ε of replan `replan` of the episode with seed `seed` (standard normal).
    pub fn noise(&self, seed: u64, replan: u64) -> candle_core::Result<Tensor> {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(mix(seed ^ 0xC05_0005) ^ replan));
        let n = self.codec.sample_len();
        let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
        Tensor::from_vec(v, self.codec.shape(1), &self.device)
    }

    /// The final sample `[1, C, T, H, W]` of a native replan of `obs` with noise `eps`.
    pub fn sample(&self, obs: &Observation, eps: &Tensor) -> Result<Tensor, PolicyError> {
        let clean = Tensor::from_vec(self.codec.condition(obs), self.codec.shape(1), &self.device)?;
        let text = Tensor::from_vec(obs.goal.context_tokens(), (1, CONTEXT_TOKENS, CONTEXT_DIM), &self.device)?;
        let cond = self.denoiser.prepare(&text, &clean, None)?;
        Ok(sampler::sample(&self.denoiser, &cond, &self.solver, eps)?)
    }

    pub fn codec(&self) -> &LatentCodec {
        &self.codec
    }
}

impl Policy for TinyPolicy {
    fn name(&self) -> String {
        "tiny-cosmos".into()
    }

    fn reset(&mut self, spec: &EpisodeSpec) {
        self.episode_seed = spec.seed;
        self.replan = 0;
    }

    fn act(&mut self, obs: &Observation, _world: &World) -> Result<Vec<Action>, PolicyError> {
        let eps = self.noise(self.episode_seed, self.replan)?;
        self.replan += 1;
        let sample = self.sample(obs, &eps)?;
        Ok(self.codec.actions(&sample)?)
    }
}
