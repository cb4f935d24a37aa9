//! Cosmos Policy's text encoder: the `google-t5/t5-11b` encoder through candle-transformers'
//! `t5::T5EncoderModel`, used as is (spec encoders §1, "t5-11b"), wrapped to Cosmos's layout
//! `[1, 512, 1024]`: the prompt's rows, zero rows after it.
//!
//! candle's model has no attention-mask input, so it runs on the real tokens only (batch 1, no
//! padding) and the zero rows are appended afterwards. That equals Cosmos's masked padded call
//! on the real rows: masked keys contribute nothing and the relative bias depends only on
//! offsets; the padded rows are zeroed by Cosmos anyway.
//!
//! Precision (candle's code): T5 LayerNorm statistics in f32, everything else — the attention
//! softmax included — in the `VarBuilder`'s dtype. f32 is the reference path, bf16 the speed
//! path; f16 is refused (T5 overflows in f16 without HF's clamping, which candle lacks).

use std::path::Path;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::t5;
use serde_json::Value;
use wamachine_core::checkpoint::{build_strict, Checkpoint, KeyMap};

use crate::config::ConfigError;
use crate::encoder::{zero_pad_rows, TextEncoder};
use crate::tokenizer::Tokens;
use crate::umt5::LoadError;

/// `google-t5/t5-11b` (its HF `config.json`): d_model 1024, 128 heads × 128, d_ff 65536 ReLU
/// (not gated), 24 layers, vocab 32128, 32 buckets, max distance 128, one bias table (block 0).
pub fn t5_11b() -> t5::Config {
    t5::Config {
        vocab_size: 32_128,
        d_model: 1024,
        d_kv: 128,
        d_ff: 65_536,
        num_layers: 24,
        num_decoder_layers: Some(24),
        num_heads: 128,
        relative_attention_num_buckets: 32,
        relative_attention_max_distance: 128,
        dropout_rate: 0.1,
        layer_norm_epsilon: 1e-6,
        initializer_factor: 1.0,
        feed_forward_proj: t5::ActivationWithOptionalGating { gated: false, activation: candle_nn::Activation::Relu },
        tie_word_embeddings: true,
        is_decoder: false,
        is_encoder_decoder: true,
        use_cache: true,
        pad_token_id: 0,
        eos_token_id: 1,
        decoder_start_token_id: Some(0),
    }
}

/// A candle `t5::Config` from a Hugging Face T5 `config.json`.
pub fn t5_config_from_json(json: &Value) -> std::result::Result<t5::Config, ConfigError> {
    serde_json::from_value(json.clone())
        .map_err(|e| ConfigError::Invalid { field: "config.json".into(), reason: e.to_string() })
}

/// The T5 encoder of Cosmos Policy: candle's `T5EncoderModel` plus zero padding.
#[derive(Clone, Debug)]
pub struct T5Encoder {
    model: t5::T5EncoderModel,
    id: String,
}

impl T5Encoder {
    /// The encoder's keys in a full HF T5 checkpoint (`google-t5/t5-11b`): the decoder and the
    /// (tied) `lm_head` skipped, the tied copy `encoder.embed_tokens.weight` collapsed onto
    /// `shared.weight` (verified to be the same tensor).
    pub fn keymap() -> KeyMap {
        KeyMap::new()
            .skip("decoder.*", "T5 decoder, unused by the encoder")
            .skip("lm_head.weight", "LM head, unused by the encoder")
            .alias("encoder.embed_tokens.weight", "shared.weight")
    }

    /// Builds candle's encoder from `vb` (HF key names). Its [`TextEncoder::id`] is `t5`;
    /// [`load`](Self::load) names the file and dtype instead.
    pub fn new(cfg: &t5::Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self { model: t5::T5EncoderModel::load(vb, cfg)?, id: "t5".into() })
    }

    /// Loads a HF T5 checkpoint (safetensors or `torch.save`) strictly through [`Self::keymap`].
    pub fn load(
        cfg: &t5::Config,
        path: impl AsRef<Path>,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        LoadError::check_dtype(dtype)?;
        let ckpt = Checkpoint::open(path.as_ref())?.map(&Self::keymap())?;
        let mut model = build_strict(&ckpt, dtype, device, |vb| Self::new(cfg, vb))?;
        model.id = format!("t5:{}:{dtype:?}", path.as_ref().display());
        Ok(model)
    }

    pub fn device(&self) -> &Device {
        self.model.device()
    }

    /// candle's encoder output `[B, L, d_model]` for unpadded ids `[B, L]` (no mask).
    pub fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        // candle's `forward` takes `&mut self` for the decoder's KV cache, which the encoder
        // never uses; the clone shares every weight (tensors are reference-counted)
        self.model.clone().forward(ids)
    }
}

impl TextEncoder for T5Encoder {
    fn id(&self) -> &str {
        &self.id
    }

    /// `[1, text_len, d_model]`: candle's encoder on the real tokens, then zero rows.
    fn encode(&self, tokens: &Tokens) -> Result<Tensor> {
        let ids = Tensor::new(tokens.real_ids(), self.device())?.unsqueeze(0)?;
        zero_pad_rows(&self.forward(&ids)?, tokens.text_len())
    }
}
