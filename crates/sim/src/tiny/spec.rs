//! The size of the tiny model and the Cosmos config it maps to.

use serde::{Deserialize, Serialize};
use wamachine_cosmos::{Config, Layout, RopeBuffers, SamplerConfig};

use crate::config::TaskConfig;
use crate::world::{ACTION_DIM, CONTEXT_DIM, PROPRIO_DIM};

/// Architecture hyper-parameters of the tiny model (everything else is Cosmos Policy's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TinySpec {
    /// Side `f` of the pixel block one latent position codes (the VAE's 8× in Cosmos): an
    /// `S×S` image becomes an `S/f × S/f` latent.
    pub block: usize,
    /// Largest `u + v` of the kept 2-D DCT frequencies of a block (2: six per colour).
    pub dct_max_order: usize,
    /// DiT width D.
    pub model_channels: usize,
    /// DiT blocks L.
    pub num_blocks: usize,
    pub num_heads: usize,
    pub adaln_lora_dim: usize,
    pub mlp_ratio: f64,
}

impl TinySpec {
    /// The shipped size.
    pub fn shipped() -> Self {
        Self {
            block: 8,
            dct_max_order: 2,
            model_channels: 96,
            num_blocks: 8,
            num_heads: 4,
            adaln_lora_dim: 24,
            mlp_ratio: 4.0,
        }
    }

    /// DCT terms kept per colour channel: `(u, v)` with `u + v ≤ dct_max_order`.
    pub fn dct_terms(&self) -> usize {
        let k = self.dct_max_order + 1;
        k * (k + 1) / 2
    }

    /// A short size label, e.g. `D96-L8`.
    pub fn size_label(&self) -> String {
        format!("D{}-L{}", self.model_channels, self.num_blocks)
    }

    /// Latent channels: three colours × [`TinySpec::dct_terms`].
    pub fn latent_channels(&self) -> usize {
        3 * self.dct_terms()
    }

    /// The Cosmos config: the LIBERO frame layout (0 blank, 1 proprio, 2 wrist, 3 primary |
    /// 4 actions, 5 future proprio, 6 future wrist, 7 future primary, 8 value) over latents of
    /// [`TinySpec::latent_channels`] channels and `S/f × S/f` positions, spatial patch 2, the text context = the
    /// one-hot instruction ([`crate::Goal::context`]), the LIBERO sampler (Karras σ 80 → 4,
    /// ρ 7, 5 calls, RES 2ab).
    pub fn cosmos_config(&self, task: &TaskConfig) -> Config {
        let side = task.image_size / self.block.max(1);
        Config {
            in_channels: self.latent_channels(),
            out_channels: self.latent_channels(),
            patch_spatial: 2,
            patch_temporal: 1,
            model_channels: self.model_channels,
            num_blocks: self.num_blocks,
            num_heads: self.num_heads,
            mlp_ratio: self.mlp_ratio,
            adaln_lora_dim: self.adaln_lora_dim,
            crossattn_emb_channels: CONTEXT_DIM,
            max_img_h: side.max(2),
            max_img_w: side.max(2),
            max_frames: 16,
            rope_t_extrapolation_ratio: 1.0,
            rope_h_extrapolation_ratio: 3.0,
            rope_w_extrapolation_ratio: 3.0,
            rope_buffers: RopeBuffers::F32,
            layout: Layout {
                latent_height: side,
                latent_width: side,
                action_chunk: task.chunk,
                action_dim: ACTION_DIM,
                proprio_dim: PROPRIO_DIM,
                ..Layout::libero()
            },
            sampler: SamplerConfig { sigma_max: 80.0, sigma_min: 4.0, rho: 7.0, num_stages: 5, noise_seed: 195 },
        }
    }

    /// Checks that the image folds into the latent and the Cosmos config is valid.
    pub fn validate(&self, task: &TaskConfig) -> Result<(), String> {
        let f = self.block;
        if f == 0 || !task.image_size.is_multiple_of(f) || !(task.image_size / f).is_multiple_of(2) {
            return Err(format!(
                "block {f} must divide image_size {} into an even latent side (DiT patch 2)",
                task.image_size
            ));
        }
        if self.dct_max_order > 2 * (f - 1) || self.dct_terms() > f * f {
            return Err(format!("dct_max_order {} does not fit an {f}×{f} block", self.dct_max_order));
        }
        self.cosmos_config(task).validate().map_err(|e| e.to_string())
    }
}

impl Default for TinySpec {
    fn default() -> Self {
        Self::shipped()
    }
}
