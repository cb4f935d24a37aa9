//! [`Config`]: the Hugging Face `config.json` of `Qwen3VLForConditionalGeneration`
//! (`text_config`, `vision_config`, special token ids), with the real variant
//! [`Config::qwen3_vl_2b`] and a strict reader [`Config::from_hf_json`]. The serde form (a
//! model file's table) has the same field names, `rope_scaling` flattened into `text_config`.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use wamachine_core::json::{Json, JsonError};
use wamachine_core::nn::Activation;

/// A bad or missing field of a config, named by its JSON path.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// Missing, or of the wrong JSON type.
    #[error(transparent)]
    Json(#[from] JsonError),
    /// Read, but not a value the architecture allows.
    #[error("config field `{field}` = {value}: expected {expected}")]
    Invalid { field: String, value: String, expected: String },
}

/// Precision of a rotary `inv_freq` buffer. HF computes it in f32; a model instantiated in bf16
/// holds it rounded to bf16 — Motus builds its VLM with `_from_config(torch_dtype=bf16)` and
/// `.to(bf16)`, so the official Motus numerics (and its goldens, cast back to f32) use the
/// rounded frequencies for both the text M-RoPE and the vision rotary.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InvFreq {
    F32,
    Bf16,
}

impl InvFreq {
    /// `w` as the buffer holds it.
    pub fn round(self, w: f32) -> f32 {
        match self {
            InvFreq::F32 => w,
            InvFreq::Bf16 => half::bf16::from_f32(w).to_f32(),
        }
    }
}

/// The language model (`text_config`, HF `Qwen3VLTextConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextConfig {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub intermediate_size: usize,
    pub vocab_size: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    /// `mrope_section` = (t, h, w) frequency counts; t takes what the interleaved h/w slots leave.
    pub mrope_section: [usize; 3],
    #[serde(with = "hf_act")]
    pub hidden_act: Activation,
    pub attention_bias: bool,
    /// `lm_head.weight` = `embed_tokens.weight` (the encoder never reads `lm_head`).
    pub tie_word_embeddings: bool,
    /// Precision of the M-RoPE frequencies (not in `config.json`; HF default f32).
    pub inv_freq: InvFreq,
}

/// The vision tower (`vision_config`, HF `Qwen3VLVisionConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    pub depth: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_heads: usize,
    pub in_channels: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub spatial_merge_size: usize,
    pub out_hidden_size: usize,
    /// Rows of the learned position table, a square grid side².
    pub num_position_embeddings: usize,
    /// Vision blocks whose outputs feed the DeepStack mergers (merger j → text layer j).
    pub deepstack_visual_indexes: Vec<usize>,
    #[serde(with = "hf_act")]
    pub hidden_act: Activation,
    /// Precision of the 2-D rotary frequencies (not in `config.json`; HF default f32).
    pub inv_freq: InvFreq,
}

/// `Qwen3VLForConditionalGeneration` as far as the last hidden state needs it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    #[serde(rename = "text_config")]
    pub text: TextConfig,
    #[serde(rename = "vision_config")]
    pub vision: VisionConfig,
    pub image_token_id: u32,
    pub video_token_id: u32,
    pub vision_start_token_id: u32,
    pub vision_end_token_id: u32,
}

impl VisionConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }

    /// Features of one flattened patch: `in_channels · temporal_patch · patch²`.
    pub fn patch_features(&self) -> usize {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }

    /// Side of the square learned position grid.
    pub fn num_grid_per_side(&self) -> usize {
        (self.num_position_embeddings as f64).sqrt().round() as usize
    }

    /// Width of a 2×2 (merge²) group of patches, the mergers' input.
    pub fn merged_hidden_size(&self) -> usize {
        self.hidden_size * self.spatial_merge_size * self.spatial_merge_size
    }
}

impl Config {
    /// Qwen/Qwen3-VL-2B-Instruct (motus.md §2.4): 2,127,532,032 parameters.
    pub fn qwen3_vl_2b() -> Self {
        Self {
            text: TextConfig {
                hidden_size: 2048,
                num_hidden_layers: 28,
                num_attention_heads: 16,
                num_key_value_heads: 8,
                head_dim: 128,
                intermediate_size: 6144,
                vocab_size: 151_936,
                rms_norm_eps: 1e-6,
                rope_theta: 5_000_000.0,
                mrope_section: [24, 20, 20],
                hidden_act: Activation::Silu,
                attention_bias: false,
                tie_word_embeddings: true,
                inv_freq: InvFreq::F32,
            },
            vision: VisionConfig {
                depth: 24,
                hidden_size: 1024,
                intermediate_size: 4096,
                num_heads: 16,
                in_channels: 3,
                patch_size: 16,
                temporal_patch_size: 2,
                spatial_merge_size: 2,
                out_hidden_size: 2048,
                num_position_embeddings: 2304,
                deepstack_visual_indexes: vec![5, 11, 17],
                hidden_act: Activation::GeluTanh,
                inv_freq: InvFreq::F32,
            },
            image_token_id: 151_655,
            video_token_id: 151_656,
            vision_start_token_id: 151_652,
            vision_end_token_id: 151_653,
        }
    }

    /// The Qwen3-VL-2B inside Motus: [`Self::qwen3_vl_2b`] with the bf16-rounded rotary
    /// frequencies of the official Motus model ([`InvFreq`]).
    pub fn motus_vlm() -> Self {
        Self::qwen3_vl_2b().with_inv_freq(InvFreq::Bf16)
    }

    /// The same model with both rotary frequency buffers held as `inv_freq` says.
    pub fn with_inv_freq(mut self, inv_freq: InvFreq) -> Self {
        self.text.inv_freq = inv_freq;
        self.vision.inv_freq = inv_freq;
        self
    }

    /// Reads a Hugging Face `config.json` (the goldens' `config.json` has the same layout).
    /// Fields the last hidden state does not depend on (`max_position_embeddings`, dropout,
    /// initializer range, bos/eos ids, …) are ignored; every field it does depend on must be
    /// present and valid, and the error names the first one that is not.
    ///
    /// RoPE: `text_config.rope_parameters` (transformers ≥ 5) or `text_config.rope_scaling` +
    /// `rope_theta`; `rope_type` must be `default`. `mrope_interleaved` is not read: HF's
    /// Qwen3-VL always interleaves. The rotary frequencies are f32 ([`Self::with_inv_freq`]).
    pub fn from_hf_json(json: &Value) -> Result<Self, ConfigError> {
        let root = Json::root(json);
        let t = root.field("text_config")?;
        let v = root.field("vision_config")?;
        let rope = match t.value().get("rope_parameters") {
            Some(_) => t.field("rope_parameters")?,
            None => t.field("rope_scaling")?,
        };
        let rope_type = rope.field("rope_type")?;
        if rope_type.value().as_str() != Some("default") {
            return Err(rope_type.invalid("\"default\" (no RoPE scaling)").into());
        }
        let theta = match rope.value().get("rope_theta") {
            Some(_) => rope.field("rope_theta")?,
            None => t.field("rope_theta")?,
        };
        let section = rope.field("mrope_section")?;
        let section: [usize; 3] =
            section.usize_list()?.try_into().map_err(|_| section.invalid("three sizes [t, h, w]"))?;
        let tie = match t.value().get("tie_word_embeddings") {
            Some(_) => t.field("tie_word_embeddings")?.bool()?,
            None => root.field("tie_word_embeddings")?.bool()?,
        };
        let cfg = Self {
            text: TextConfig {
                hidden_size: t.field("hidden_size")?.usize()?,
                num_hidden_layers: t.field("num_hidden_layers")?.usize()?,
                num_attention_heads: t.field("num_attention_heads")?.usize()?,
                num_key_value_heads: t.field("num_key_value_heads")?.usize()?,
                head_dim: t.field("head_dim")?.usize()?,
                intermediate_size: t.field("intermediate_size")?.usize()?,
                vocab_size: t.field("vocab_size")?.usize()?,
                rms_norm_eps: t.field("rms_norm_eps")?.f64()?,
                rope_theta: theta.f64()?,
                mrope_section: section,
                hidden_act: activation(&t.field("hidden_act")?)?,
                attention_bias: t.field("attention_bias")?.bool()?,
                tie_word_embeddings: tie,
                inv_freq: InvFreq::F32,
            },
            vision: VisionConfig {
                depth: v.field("depth")?.usize()?,
                hidden_size: v.field("hidden_size")?.usize()?,
                intermediate_size: v.field("intermediate_size")?.usize()?,
                num_heads: v.field("num_heads")?.usize()?,
                in_channels: v.field("in_channels")?.usize()?,
                patch_size: v.field("patch_size")?.usize()?,
                temporal_patch_size: v.field("temporal_patch_size")?.usize()?,
                spatial_merge_size: v.field("spatial_merge_size")?.usize()?,
                out_hidden_size: v.field("out_hidden_size")?.usize()?,
                num_position_embeddings: v.field("num_position_embeddings")?.usize()?,
                deepstack_visual_indexes: v.field("deepstack_visual_indexes")?.usize_list()?,
                hidden_act: activation(&v.field("hidden_act")?)?,
                inv_freq: InvFreq::F32,
            },
            image_token_id: root.field("image_token_id")?.u32()?,
            video_token_id: root.field("video_token_id")?.u32()?,
            vision_start_token_id: root.field("vision_start_token_id")?.u32()?,
            vision_end_token_id: root.field("vision_end_token_id")?.u32()?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The goldens' `config.json` is the HF one ([`Self::from_hf_json`]).
    pub fn from_golden_json(json: &Value) -> Result<Self, ConfigError> {
        Self::from_hf_json(json)
    }

    /// Checks sizes and their consistency; the error names the first bad field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let (t, v) = (&self.text, &self.vision);
        let bad = |field: &str, value: String, expected: String| {
            Err(ConfigError::Invalid { field: field.into(), value, expected })
        };
        let positive = [
            ("text_config.hidden_size", t.hidden_size),
            ("text_config.num_hidden_layers", t.num_hidden_layers),
            ("text_config.num_attention_heads", t.num_attention_heads),
            ("text_config.num_key_value_heads", t.num_key_value_heads),
            ("text_config.head_dim", t.head_dim),
            ("text_config.intermediate_size", t.intermediate_size),
            ("text_config.vocab_size", t.vocab_size),
            ("vision_config.depth", v.depth),
            ("vision_config.hidden_size", v.hidden_size),
            ("vision_config.intermediate_size", v.intermediate_size),
            ("vision_config.num_heads", v.num_heads),
            ("vision_config.in_channels", v.in_channels),
            ("vision_config.patch_size", v.patch_size),
            ("vision_config.temporal_patch_size", v.temporal_patch_size),
            ("vision_config.spatial_merge_size", v.spatial_merge_size),
            ("vision_config.out_hidden_size", v.out_hidden_size),
            ("vision_config.num_position_embeddings", v.num_position_embeddings),
        ];
        for (field, value) in positive {
            if value == 0 {
                return bad(field, "0".into(), "a positive integer".into());
            }
        }
        if !t.head_dim.is_multiple_of(2) {
            return bad("text_config.head_dim", t.head_dim.to_string(), "an even number".into());
        }
        if !t.num_attention_heads.is_multiple_of(t.num_key_value_heads) {
            let expected = format!("a divisor of num_attention_heads = {}", t.num_attention_heads);
            return bad("text_config.num_key_value_heads", t.num_key_value_heads.to_string(), expected);
        }
        // the h slots k = 1, 4, … and the w slots k = 2, 5, … (k < 3·section) must lie below
        // head_dim/2, so that t owns exactly the remaining section[0] frequencies
        let ([_, sh, sw], half) = (t.mrope_section, t.head_dim / 2);
        if t.mrope_section.iter().sum::<usize>() != half || 3 * sh > half + 1 || 3 * sw > half {
            let expected = format!("[t, h, w] summing to head_dim/2 = {half} with 3·h ≤ {} and 3·w ≤ {half}", half + 1);
            return bad("text_config.rope_scaling.mrope_section", format!("{:?}", t.mrope_section), expected);
        }
        if !v.hidden_size.is_multiple_of(v.num_heads) || !v.head_dim().is_multiple_of(4) {
            let expected =
                format!("a divisor of vision hidden_size = {} leaving a head dim divisible by 4", v.hidden_size);
            return bad("vision_config.num_heads", v.num_heads.to_string(), expected);
        }
        let side = v.num_grid_per_side();
        if side * side != v.num_position_embeddings {
            let (n, expected) = (v.num_position_embeddings, "a perfect square (side² grid)".to_string());
            return bad("vision_config.num_position_embeddings", n.to_string(), expected);
        }
        if let Some(i) = v.deepstack_visual_indexes.iter().find(|&&i| i >= v.depth) {
            let expected = format!("vision block indices below depth = {}", v.depth);
            return bad("vision_config.deepstack_visual_indexes", i.to_string(), expected);
        }
        if v.deepstack_visual_indexes.len() > t.num_hidden_layers {
            let n = v.deepstack_visual_indexes.len();
            let expected =
                format!("at most num_hidden_layers = {} entries (merger j feeds text layer j)", t.num_hidden_layers);
            return bad("vision_config.deepstack_visual_indexes", format!("{n} entries"), expected);
        }
        if v.out_hidden_size != t.hidden_size {
            let expected = format!("text_config.hidden_size = {}", t.hidden_size);
            return bad("vision_config.out_hidden_size", v.out_hidden_size.to_string(), expected);
        }
        Ok(())
    }
}

/// The HF `ACT2FN` name of an activation.
fn act_name(act: Activation) -> &'static str {
    match act {
        Activation::Silu => "silu",
        Activation::GeluTanh => "gelu_pytorch_tanh",
        Activation::GeluErf => "gelu",
    }
}

/// The activation of an HF `ACT2FN` name.
fn act_from_name(name: &str) -> Option<Activation> {
    [Activation::Silu, Activation::GeluTanh, Activation::GeluErf].into_iter().find(|&a| act_name(a) == name)
}

const ACT_NAMES: &str = "\"silu\", \"gelu_pytorch_tanh\" or \"gelu\"";

fn activation(j: &Json) -> Result<Activation, JsonError> {
    j.value().as_str().and_then(act_from_name).ok_or_else(|| j.invalid(ACT_NAMES))
}

/// Serde of an activation by its HF name.
mod hf_act {
    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    use super::{act_from_name, act_name, Activation, ACT_NAMES};

    pub fn serialize<S: Serializer>(act: &Activation, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(act_name(*act))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Activation, D::Error> {
        let name = String::deserialize(d)?;
        act_from_name(&name).ok_or_else(|| D::Error::custom(format!("activation \"{name}\", expected {ACT_NAMES}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn golden_json() -> Value {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/qwen3vl/config.json"))
                .unwrap();
        serde_json::from_str(&text).unwrap()
    }

    #[test]
    fn reads_the_golden_config() {
        let cfg = Config::from_hf_json(&golden_json()).unwrap();
        assert_eq!(cfg.text.mrope_section, [4, 2, 2]);
        assert_eq!((cfg.text.head_dim, cfg.text.num_key_value_heads, cfg.text.rope_theta), (16, 2, 5e6));
        assert_eq!(cfg.vision.deepstack_visual_indexes, vec![0, 2]);
        assert_eq!((cfg.vision.num_grid_per_side(), cfg.vision.patch_features()), (8, 1536));
        assert_eq!(cfg.vision.hidden_act, Activation::GeluTanh);
        assert_eq!((cfg.image_token_id, cfg.vision_start_token_id), (509, 507));
    }

    #[test]
    fn real_variant_is_consistent() {
        Config::qwen3_vl_2b().validate().unwrap();
    }

    #[test]
    fn serde_form_uses_the_hf_names() {
        for cfg in [Config::motus_vlm(), Config::from_hf_json(&golden_json()).unwrap()] {
            let value = serde_json::to_value(&cfg).unwrap();
            assert_eq!(value["text_config"]["hidden_act"], "silu");
            assert_eq!(value["vision_config"]["hidden_act"], "gelu_pytorch_tanh");
            assert_eq!(serde_json::from_value::<Config>(value).unwrap(), cfg);
        }
        let mut value = serde_json::to_value(Config::motus_vlm()).unwrap();
        assert_eq!(value["text_config"]["inv_freq"], "bf16");
        value["vision_config"]["hidden_act"] = "relu".into();
        let err = serde_json::from_value::<Config>(value).unwrap_err().to_string();
        assert!(err.contains("\"relu\""), "{err}");
    }

    #[test]
    fn errors_name_the_field() {
        let field = |edit: &dyn Fn(&mut Value)| {
            let mut json = golden_json();
            edit(&mut json);
            match Config::from_hf_json(&json).unwrap_err() {
                ConfigError::Json(JsonError { path: field, .. }) | ConfigError::Invalid { field, .. } => field,
            }
        };
        let remove = |path: &'static [&'static str]| {
            move |j: &mut Value| {
                let (last, parents) = path.split_last().unwrap();
                let mut v = j;
                for p in parents {
                    v = v.get_mut(*p).unwrap();
                }
                v.as_object_mut().unwrap().remove(*last);
            }
        };
        assert_eq!(field(&remove(&["vision_config", "in_channels"])), "vision_config.in_channels");
        assert_eq!(field(&remove(&["text_config", "rope_scaling"])), "text_config.rope_scaling");
        assert_eq!(field(&remove(&["image_token_id"])), "image_token_id");
        assert_eq!(
            field(&|j| j["text_config"]["rope_scaling"]["rope_type"] = "yarn".into()),
            "text_config.rope_scaling.rope_type"
        );
        assert_eq!(
            field(&|j| j["text_config"]["rope_scaling"]["mrope_section"] = serde_json::json!([4, 3, 2])),
            "text_config.rope_scaling.mrope_section"
        );
        assert_eq!(field(&|j| j["text_config"]["num_key_value_heads"] = 3.into()), "text_config.num_key_value_heads");
        assert_eq!(
            field(&|j| j["vision_config"]["num_position_embeddings"] = 60.into()),
            "vision_config.num_position_embeddings"
        );
        assert_eq!(
            field(&|j| j["vision_config"]["deepstack_visual_indexes"] = serde_json::json!([0, 4])),
            "vision_config.deepstack_visual_indexes"
        );
        assert_eq!(field(&|j| j["vision_config"]["hidden_act"] = "relu".into()), "vision_config.hidden_act");
        // transformers ≥ 5 layout: rope_parameters with the theta inside
        let mut json = golden_json();
        let t = json["text_config"].as_object_mut().unwrap();
        let mut params = t.remove("rope_scaling").unwrap();
        params["rope_theta"] = t.remove("rope_theta").unwrap();
        t.insert("rope_parameters".into(), params);
        assert_eq!(Config::from_hf_json(&json).unwrap().text.rope_theta, 5e6);
    }
}
