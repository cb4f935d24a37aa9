//! The size of the reacher Fast-WAM model, its clip layout, and the Fast-WAM config they map to.

use serde::{Deserialize, Serialize};
use wamachine_fastwam::{ActionConfig, Config, SamplerConfig, Sizes, VideoConfig};

use crate::clips::ClipLayout;
use crate::config::TaskConfig;
use crate::world::{ACTION_DIM, CONTEXT_DIM, CONTEXT_TOKENS, PROPRIO_DIM};

/// Architecture and layout hyper-parameters (everything else is Fast-WAM-IDM's: patch (1, 2, 2),
/// eps 1e-6, 10 sampler steps, shift 5 in both branches).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FastWamSpec {
    /// Side `f` of the pixel block one latent position codes: an `S×S` camera becomes an
    /// `S/f × S/f` latent, the two cameras side by side `S/f × 2S/f`.
    pub block: usize,
    /// Largest `u + v` of the kept 2-D DCT frequencies of a block (2: six per colour).
    pub dct_max_order: usize,
    /// Blocks L of each expert (they must be equal: one joint attention per layer).
    pub num_layers: usize,
    /// Attention heads × head width of both experts (shared attention width A).
    pub num_heads: usize,
    pub head_dim: usize,
    /// Video expert width D and FFN width.
    pub video_dim: usize,
    pub video_ffn_dim: usize,
    /// Action expert width D_a and FFN width.
    pub action_width: usize,
    pub action_ffn_dim: usize,
    /// Width of the sinusoidal timestep features of both experts.
    pub freq_dim: usize,
    /// Actions the model predicts per replan (Fast-WAM: 32).
    pub action_horizon: usize,
    /// Control steps between consecutive video frames (Fast-WAM: `action_video_freq_ratio` 4).
    pub frame_stride: usize,
}

impl FastWamSpec {
    /// The shipped size: the real depth (30 + 30 blocks) at small widths.
    pub fn shipped() -> Self {
        Self {
            block: 8,
            dct_max_order: 2,
            num_layers: 30,
            num_heads: 4,
            head_dim: 24,
            video_dim: 64,
            video_ffn_dim: 256,
            action_width: 48,
            action_ffn_dim: 192,
            freq_dim: 64,
            action_horizon: 16,
            frame_stride: 4,
        }
    }

    /// The image code and clips of its training data.
    pub fn clip_layout(&self) -> ClipLayout {
        ClipLayout {
            block: self.block,
            dct_max_order: self.dct_max_order,
            horizon: self.action_horizon,
            stride: self.frame_stride,
        }
    }

    /// The Fast-WAM config: video latents `[C, 1 + H_a/stride, S/f, 2S/f]`, the goal's one-hot
    /// context tokens as the text, the 4-D proprio as the proprio token, 2-D actions.
    pub fn fastwam_config(&self, task: &TaskConfig) -> Config {
        let layout = self.clip_layout();
        let (frames, height, width) = layout.latent_grid(task);
        let c = layout.latent_channels();
        Config {
            video: VideoConfig {
                num_layers: self.num_layers,
                hidden_dim: self.video_dim,
                num_heads: self.num_heads,
                head_dim: self.head_dim,
                ffn_dim: self.video_ffn_dim,
                freq_dim: self.freq_dim,
                text_dim: CONTEXT_DIM,
                in_dim: c,
                out_dim: c,
                patch_size: [1, 2, 2],
                eps: 1e-6,
            },
            action: ActionConfig {
                num_layers: self.num_layers,
                hidden_dim: self.action_width,
                num_heads: self.num_heads,
                head_dim: self.head_dim,
                ffn_dim: self.action_ffn_dim,
                freq_dim: self.freq_dim,
                text_dim: CONTEXT_DIM,
                action_dim: ACTION_DIM,
                eps: 1e-6,
            },
            proprio_dim: PROPRIO_DIM,
            sampler: SamplerConfig { num_inference_steps: 10, video_shift: 5.0, action_shift: 5.0 },
            sizes: Sizes {
                latent_frames: frames,
                latent_height: height,
                latent_width: width,
                action_horizon: self.action_horizon,
                text_len: CONTEXT_TOKENS,
            },
        }
    }

    /// Checks the clip layout against the task ([`ClipLayout::validate`]) and the Fast-WAM
    /// config.
    pub fn validate(&self, task: &TaskConfig) -> Result<(), String> {
        self.clip_layout().validate(task)?;
        self.fastwam_config(task).validate().map_err(|e| e.to_string())
    }
}

impl Default for FastWamSpec {
    fn default() -> Self {
        Self::shipped()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_layout() {
        let task = TaskConfig::reacher();
        let spec = FastWamSpec::shipped();
        spec.validate(&task).unwrap();
        let cfg = spec.fastwam_config(&task);
        // frames at steps 0, 4, 8, 12, 16 of [18 × 4 × 8] latents: 8 tokens per frame
        assert_eq!((cfg.sizes.latent_frames, cfg.sizes.latent_height, cfg.sizes.latent_width), (5, 4, 8));
        assert_eq!((cfg.video_tokens(), cfg.video.in_dim, cfg.sizes.action_horizon), (40, 18, 16));
        assert_eq!((cfg.video.num_layers, cfg.action.num_layers), (30, 30));
    }

    #[test]
    fn bad_specs_name_the_problem() {
        let task = TaskConfig::reacher();
        let with = |f: fn(&mut FastWamSpec)| {
            let mut s = FastWamSpec::shipped();
            f(&mut s);
            s.validate(&task).unwrap_err()
        };
        assert!(with(|s| s.block = 5).contains("block 5"));
        assert!(with(|s| s.frame_stride = 3).contains("frame_stride 3"));
        assert!(with(|s| s.action_horizon = 4).contains("shorter"));
        assert!(with(|s| s.head_dim = 16).contains("video.head_dim"));
        assert!(with(|s| s.num_layers = 0).contains("video.num_layers"));
    }
}
