//! The VLM side of Motus: the interface a Qwen3-VL implementation provides (spec §2.4, §7 step 3)
//! and the `vlm_model.*` part of the checkpoint, which that component owns.
//!
//! The denoiser only consumes the VLM's last hidden state (after its final RMSNorm), once per
//! replan: [`VlmFeatures`] → `und_expert.vlm_adapter` → `h_u^0` (cached in the
//! [`Condition`](crate::Condition)). The official loop recomputes it 11 times per replan with the
//! same result; computing it once is exact.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};
use wamachine_core::checkpoint::{Checkpoint, CheckpointError};
use wamachine_qwen3vl::{Grid, Inputs, Qwen3VL, LM_HEAD_SKIP};

/// The Qwen3-VL whose weights ship inside the Motus checkpoint: the `wamachine-qwen3vl` config.
pub use wamachine_qwen3vl::Config as VlmConfig;

/// Prefix of the VLM's keys in the canonical Motus state dict.
pub const VLM_PREFIX: &str = "vlm_model.";

/// The Qwen3-VL processor output for one (instruction, image) prompt (a user turn of
/// `[text, image]`, no generation prompt; spec §3).
#[derive(Clone, Debug)]
pub struct VlmPrompt {
    /// Token ids `[1, L_u]` (i64) with image-pad tokens at the image positions.
    pub input_ids: Tensor,
    /// `[1, L_u]` (i64, all ones for one prompt).
    pub attention_mask: Tensor,
    /// Flattened patches `[n_patches, channels · temporal_patch · patch²]`.
    pub pixel_values: Tensor,
    /// `[n_images, 3]` (i64): (t, h, w) patch grid of each image.
    pub image_grid_thw: Tensor,
}

/// A vision-language model whose last hidden state feeds the und expert: the interface the
/// Rust Qwen3-VL implements. It reads its weights under [`VLM_PREFIX`] of the Motus checkpoint
/// ([`VlmKeys::keys`] lists them).
pub trait VisionLanguageEncoder {
    /// `hidden_states[-1]` of the language model (= the output of its final RMSNorm).
    fn encode(&self, prompt: &VlmPrompt) -> Result<VlmFeatures>;
}

/// The Rust Qwen3-VL (crate `wamachine-qwen3vl`) as Motus's encoder.
impl VisionLanguageEncoder for Qwen3VL {
    fn encode(&self, prompt: &VlmPrompt) -> Result<VlmFeatures> {
        let inputs = Inputs {
            input_ids: prompt.input_ids.clone(),
            attention_mask: Some(prompt.attention_mask.clone()),
            pixel_values: Some(prompt.pixel_values.clone()),
            image_grid_thw: Grid::from_tensor(&prompt.image_grid_thw)?,
        };
        VlmFeatures::new(self.forward(&inputs)?)
    }
}

/// Loads the Qwen3-VL stored under [`VLM_PREFIX`] of a Motus checkpoint (the official torch file
/// or the canonical safetensors) strictly, in `dtype` on `device`. The official Motus numerics
/// use bf16-rounded rotary frequencies (`VlmConfig::motus_vlm`, `with_inv_freq(InvFreq::Bf16)`),
/// as [`Config::vlm`](crate::Config::vlm) holds them.
pub fn load_vlm(
    cfg: &VlmConfig,
    path: impl AsRef<Path>,
    dtype: DType,
    device: &Device,
) -> std::result::Result<Qwen3VL, CheckpointError> {
    let raw = Checkpoint::open(path.as_ref())?;
    let keymap = crate::load::key_map(raw.format()).select(VLM_PREFIX).skip(LM_HEAD_SKIP.0, LM_HEAD_SKIP.1);
    wamachine_qwen3vl::load_from(&raw.map(&keymap)?, cfg, dtype, device)
}

/// The VLM's last hidden state `[B, L_u, hidden]` (spec §2.4).
#[derive(Clone, Debug)]
pub struct VlmFeatures {
    last_hidden: Tensor,
}

impl VlmFeatures {
    /// Wraps `hidden_states[-1]` `[B, L_u, hidden]`.
    pub fn new(last_hidden: Tensor) -> Result<Self> {
        if last_hidden.rank() != 3 {
            candle_core::bail!("VLM last hidden state must be [B, L_u, hidden], got {:?}", last_hidden.dims());
        }
        Ok(Self { last_hidden })
    }

    pub fn last_hidden(&self) -> &Tensor {
        &self.last_hidden
    }
}

/// The `vlm_model.*` part of a Motus checkpoint, as a [`VlmConfig`] sizes it.
pub trait VlmKeys {
    /// Every key (with [`VLM_PREFIX`]) and shape of the VLM weights in the canonical state dict.
    /// The tied `lm_head.weight` is not a key of its own (the file's copy is an alias).
    fn keys(&self) -> BTreeMap<String, Vec<usize>>;

    /// Parameters of the VLM (elements over [`Self::keys`]).
    fn param_count(&self) -> usize {
        self.keys().values().map(|s| s.iter().product::<usize>()).sum()
    }

    /// Accounts for the checkpoint's VLM part: its keys under [`VLM_PREFIX`] must be exactly
    /// [`Self::keys`] with the same shapes. Every missing, mis-shaped and unexpected key is
    /// reported together, as the strict loader does for the denoiser's keys.
    fn check_checkpoint(&self, ckpt: &Checkpoint) -> std::result::Result<(), CheckpointError> {
        ckpt.check_keys(&self.keys(), |k| k.starts_with(VLM_PREFIX))
    }
}

impl VlmKeys for VlmConfig {
    fn keys(&self) -> BTreeMap<String, Vec<usize>> {
        let (t, v) = (&self.text, &self.vision);
        let mut keys = BTreeMap::new();
        let mut add = |name: String, shape: Vec<usize>| {
            keys.insert(format!("{VLM_PREFIX}{name}"), shape);
        };
        let vis = "model.visual";
        let (vh, vi) = (v.hidden_size, v.intermediate_size);
        let merged = vh * v.spatial_merge_size * v.spatial_merge_size;
        add(
            format!("{vis}.patch_embed.proj.weight"),
            vec![vh, v.in_channels, v.temporal_patch_size, v.patch_size, v.patch_size],
        );
        add(format!("{vis}.patch_embed.proj.bias"), vec![vh]);
        add(format!("{vis}.pos_embed.weight"), vec![v.num_position_embeddings, vh]);
        for l in 0..v.depth {
            let b = format!("{vis}.blocks.{l}");
            for norm in ["norm1", "norm2"] {
                add(format!("{b}.{norm}.weight"), vec![vh]);
                add(format!("{b}.{norm}.bias"), vec![vh]);
            }
            add(format!("{b}.attn.qkv.weight"), vec![3 * vh, vh]);
            add(format!("{b}.attn.qkv.bias"), vec![3 * vh]);
            add(format!("{b}.attn.proj.weight"), vec![vh, vh]);
            add(format!("{b}.attn.proj.bias"), vec![vh]);
            add(format!("{b}.mlp.linear_fc1.weight"), vec![vi, vh]);
            add(format!("{b}.mlp.linear_fc1.bias"), vec![vi]);
            add(format!("{b}.mlp.linear_fc2.weight"), vec![vh, vi]);
            add(format!("{b}.mlp.linear_fc2.bias"), vec![vh]);
        }
        // the final merger normalizes before the 2×2 shuffle, the DeepStack mergers after it
        let mergers = std::iter::once((format!("{vis}.merger"), vh))
            .chain((0..v.deepstack_visual_indexes.len()).map(|i| (format!("{vis}.deepstack_merger_list.{i}"), merged)));
        for (m, norm) in mergers {
            add(format!("{m}.norm.weight"), vec![norm]);
            add(format!("{m}.norm.bias"), vec![norm]);
            add(format!("{m}.linear_fc1.weight"), vec![merged, merged]);
            add(format!("{m}.linear_fc1.bias"), vec![merged]);
            add(format!("{m}.linear_fc2.weight"), vec![v.out_hidden_size, merged]);
            add(format!("{m}.linear_fc2.bias"), vec![v.out_hidden_size]);
        }
        let lm = "model.language_model";
        let (h, q, kv) = (t.hidden_size, t.num_attention_heads * t.head_dim, t.num_key_value_heads * t.head_dim);
        add(format!("{lm}.embed_tokens.weight"), vec![t.vocab_size, h]);
        for l in 0..t.num_hidden_layers {
            let b = format!("{lm}.layers.{l}");
            for (proj, out, inp) in [("q_proj", q, h), ("k_proj", kv, h), ("v_proj", kv, h), ("o_proj", h, q)] {
                add(format!("{b}.self_attn.{proj}.weight"), vec![out, inp]);
                if t.attention_bias {
                    add(format!("{b}.self_attn.{proj}.bias"), vec![out]);
                }
            }
            add(format!("{b}.self_attn.q_norm.weight"), vec![t.head_dim]);
            add(format!("{b}.self_attn.k_norm.weight"), vec![t.head_dim]);
            add(format!("{b}.mlp.gate_proj.weight"), vec![t.intermediate_size, h]);
            add(format!("{b}.mlp.up_proj.weight"), vec![t.intermediate_size, h]);
            add(format!("{b}.mlp.down_proj.weight"), vec![h, t.intermediate_size]);
            add(format!("{b}.input_layernorm.weight"), vec![h]);
            add(format!("{b}.post_attention_layernorm.weight"), vec![h]);
        }
        add(format!("{lm}.norm.weight"), vec![h]);
        if !t.tie_word_embeddings {
            add("lm_head.weight".into(), vec![t.vocab_size, h]);
        }
        keys
    }
}
