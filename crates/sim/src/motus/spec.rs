//! The size of the reacher Motus model, its clip layout, and the Motus config they map to.

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use wamachine_motus::{ActionConfig, Config, UndConfig, VideoConfig, VlmConfig};
use wamachine_policy::{LatentVlm, PolicyError};

use crate::clips::ClipLayout;
use crate::config::TaskConfig;
use crate::world::{ACTION_DIM, CONTEXT_DIM, CONTEXT_TOKENS, PROPRIO_DIM};

/// Architecture and layout hyper-parameters (everything else is Motus's: patch (1, 2, 2), LayerNorm
/// eps 1e-6 in the video and action experts and 1e-5 in the und expert, the und stream fed
/// Qwen3-VL-2B-wide features, 10 plain Euler steps on `t = linspace(1, 0, 11)`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotusSpec {
    /// Side `f` of the pixel block one latent position codes: an `S×S` camera becomes an
    /// `S/f × S/f` latent, the two cameras side by side `S/f × 2S/f`.
    pub block: usize,
    /// Largest `u + v` of the kept 2-D DCT frequencies of a block (2: six per colour).
    pub dct_max_order: usize,
    /// Coupled layer groups L (one block of each expert per group).
    pub num_layers: usize,
    /// Heads of the joint attention; its head space is the video width (head dim D / heads).
    pub num_heads: usize,
    /// Video expert width D and FFN width.
    pub video_dim: usize,
    pub video_ffn_dim: usize,
    /// Action expert width D_a and FFN width.
    pub action_width: usize,
    pub action_ffn_dim: usize,
    /// Understanding expert width D_u and FFN width.
    pub und_width: usize,
    pub und_ffn_dim: usize,
    /// Width of the sinusoidal timestep features of the video and action experts.
    pub freq_dim: usize,
    /// Learned register tokens of the action stream (Motus: 4).
    pub num_registers: usize,
    /// Actions the model predicts per replan (Motus: 16).
    pub action_horizon: usize,
    /// Control steps between consecutive video frames.
    pub frame_stride: usize,
    /// Seed of the frozen projection standing in for Qwen3-VL ([`wamachine_policy::LatentVlm`]).
    pub vlm_seed: u64,
}

impl MotusSpec {
    /// The shipped size: the real depth (30 coupled groups) at small widths.
    pub fn shipped() -> Self {
        Self {
            block: 8,
            dct_max_order: 2,
            num_layers: 30,
            num_heads: 4,
            video_dim: 64,
            video_ffn_dim: 256,
            action_width: 48,
            action_ffn_dim: 192,
            und_width: 32,
            und_ffn_dim: 128,
            freq_dim: 64,
            num_registers: 4,
            action_horizon: 16,
            frame_stride: 4,
            vlm_seed: 0,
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

    /// The Motus config: video latents `[C, 1 + H_a/stride, S/f, 2S/f]`, the goal's one-hot
    /// context tokens as the text, the 4-D proprio as the state, 2-D actions, the und adapter
    /// reading features as wide as Qwen3-VL-2B's last hidden state (`vlm` is its config: the
    /// width the denoiser reads; no VLM weights belong to the model).
    pub fn motus_config(&self) -> Config {
        let c = self.clip_layout().latent_channels();
        let vlm = VlmConfig::motus_vlm();
        Config {
            video: VideoConfig {
                dim: self.video_dim,
                ffn_dim: self.video_ffn_dim,
                num_heads: self.num_heads,
                num_layers: self.num_layers,
                in_dim: c,
                out_dim: c,
                patch_size: [1, 2, 2],
                freq_dim: self.freq_dim,
                text_dim: CONTEXT_DIM,
                text_len: CONTEXT_TOKENS,
                eps: 1e-6,
            },
            action: ActionConfig {
                dim: self.action_width,
                ffn_dim: self.action_ffn_dim,
                num_layers: self.num_layers,
                state_dim: PROPRIO_DIM,
                action_dim: ACTION_DIM,
                num_actions: self.action_horizon,
                num_registers: self.num_registers,
                freq_dim: self.freq_dim,
                eps: 1e-6,
            },
            und: UndConfig {
                dim: self.und_width,
                ffn_dim: self.und_ffn_dim,
                num_layers: self.num_layers,
                vlm_dim: vlm.text.hidden_size,
                eps: 1e-5,
            },
            vlm,
        }
    }

    /// The frozen projection standing in for Qwen3-VL ([`LatentVlm`]): `A_t [W, D_t]` with
    /// entries `N(0, 1/D_t)`, `A_i [W, 4C]` with `N(0, 1/(4C))` and position codes `e [P, W]`
    /// with `N(0, 1)`, drawn in this order from `vlm_seed` (W the und adapter's input width).
    pub fn latent_vlm(&self, task: &TaskConfig, device: &Device) -> Result<LatentVlm, PolicyError> {
        let width = self.motus_config().und.vlm_dim;
        let layout = self.clip_layout();
        let (_, h, w) = layout.latent_grid(task);
        let patch = 4 * layout.latent_channels();
        let mut rng = ChaCha8Rng::seed_from_u64(self.vlm_seed);
        let mut normal = |shape: (usize, usize), std: f64| {
            let v: Vec<f32> =
                (0..shape.0 * shape.1).map(|_| (std * rng.sample::<f64, _>(StandardNormal)) as f32).collect();
            Tensor::from_vec(v, shape, device)
        };
        let text = normal((width, CONTEXT_DIM), (1.0 / CONTEXT_DIM as f64).sqrt())?;
        let image = normal((width, patch), (1.0 / patch as f64).sqrt())?;
        let position = normal(((h / 2) * (w / 2), width), 1.0)?;
        LatentVlm::new(&text, &image, &position)
    }

    /// Checks the clip layout against the task ([`ClipLayout::validate`]) and the Motus config.
    pub fn validate(&self, task: &TaskConfig) -> Result<(), String> {
        self.clip_layout().validate(task)?;
        self.motus_config().validate().map_err(|e| e.to_string())
    }
}

impl Default for MotusSpec {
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
        let spec = MotusSpec::shipped();
        spec.validate(&task).unwrap();
        let cfg = spec.motus_config();
        // frames at steps 0, 4, 8, 12, 16 of [18 × 4 × 8] latents; 21 action tokens
        assert_eq!(spec.clip_layout().latent_grid(&task), (5, 4, 8));
        assert_eq!((cfg.video.in_dim, cfg.head_dim(), cfg.action.num_tokens()), (18, 16, 21));
        assert_eq!((cfg.num_layers(), cfg.und.vlm_dim), (30, 2048));
    }

    #[test]
    fn bad_specs_name_the_problem() {
        let task = TaskConfig::reacher();
        let with = |f: fn(&mut MotusSpec)| {
            let mut s = MotusSpec::shipped();
            f(&mut s);
            s.validate(&task).unwrap_err()
        };
        assert!(with(|s| s.block = 5).contains("block 5"));
        assert!(with(|s| s.frame_stride = 3).contains("frame_stride 3"));
        assert!(with(|s| s.action_horizon = 4).contains("shorter"));
        assert!(with(|s| s.num_heads = 5).contains("video.num_heads"));
        assert!(with(|s| s.num_layers = 0).contains("video.num_layers"));
        assert!(with(|s| s.freq_dim = 63).contains("video.freq_dim"));
    }
}
