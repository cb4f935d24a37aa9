//! The Motus architecture configuration (spec §2): one [`Config`] of the three experts plus the
//! Qwen3-VL whose weights share the checkpoint.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use wamachine_core::json::{Json, JsonError};
use wamachine_qwen3vl::InvFreq;

use crate::vlm::VlmConfig;

/// A configuration value outside its domain, or a config file that cannot be read.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A field has a value the architecture does not allow.
    #[error("invalid config: `{field}` = {value}, expected {expected}")]
    Invalid { field: String, value: String, expected: String },
    /// A golden `config.json` lacks a field or holds one of the wrong type.
    #[error("config.json: {0}")]
    Json(#[from] JsonError),
    /// A model file (`models/motus.toml`) cannot be parsed.
    #[error("model file: {0}")]
    Toml(String),
}

fn invalid(field: &str, value: impl ToString, expected: impl ToString) -> ConfigError {
    ConfigError::Invalid { field: field.to_string(), value: value.to_string(), expected: expected.to_string() }
}

/// A Qwen3-VL config error, its field named under `prefix`.
fn vlm_error(prefix: &str, e: wamachine_qwen3vl::ConfigError) -> ConfigError {
    match e {
        wamachine_qwen3vl::ConfigError::Json(JsonError { path, reason }) => {
            ConfigError::Json(JsonError { path: format!("{prefix}.{path}"), reason })
        }
        wamachine_qwen3vl::ConfigError::Invalid { field, value, expected } => {
            ConfigError::Invalid { field: format!("{prefix}.{field}"), value, expected }
        }
    }
}

/// The video expert: the Wan2.2-TI2V DiT (spec §2.1). It owns the joint-attention head space
/// `num_heads × (dim / num_heads)` that the other two experts project into.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub num_heads: usize,
    pub num_layers: usize,
    /// Latent channels of the input (`in_dim`) and of the velocity (`out_dim`).
    pub in_dim: usize,
    pub out_dim: usize,
    /// Patch `(t, h, w)` of the Conv3d patch embedding (stride = kernel).
    pub patch_size: [usize; 3],
    /// Width of the timestep sinusoid (§4.1).
    pub freq_dim: usize,
    /// umT5 width and the padded context length (§4.4).
    pub text_dim: usize,
    pub text_len: usize,
    pub eps: f64,
}

/// The action expert (spec §2.2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub num_layers: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    /// Actions per chunk (the official `chunk_size` field is this + 1 for the state token).
    pub num_actions: usize,
    pub num_registers: usize,
    /// Width of the timestep sinusoid of its own time embedding (§4.1).
    pub freq_dim: usize,
    pub eps: f64,
}

impl ActionConfig {
    /// Tokens of the action stream: state, actions, registers (§3).
    pub fn num_tokens(&self) -> usize {
        1 + self.num_actions + self.num_registers
    }

    /// Rows of the positional buffer `input_encoder.pos_embedding` (one more than the tokens).
    pub fn pos_len(&self) -> usize {
        self.num_tokens() + 1
    }
}

/// The understanding expert (spec §2.3).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UndConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub num_layers: usize,
    /// Width of the VLM hidden state the adapter reads.
    pub vlm_dim: usize,
    pub eps: f64,
}

/// The whole Motus network: three experts in `num_layers` coupled layer groups, plus the
/// VLM (its weights are in the checkpoint, owned by the VLM component).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub video: VideoConfig,
    pub action: ActionConfig,
    pub und: UndConfig,
    /// With the official bf16-rounded rotary frequencies ([`InvFreq::Bf16`]).
    pub vlm: VlmConfig,
}

impl Config {
    /// The RoboTwin 2.0 deployment (`motus-robotics/Motus_robotwin2`, spec §2).
    pub fn robotwin2() -> Self {
        Self {
            video: VideoConfig {
                dim: 3072,
                ffn_dim: 14336,
                num_heads: 24,
                num_layers: 30,
                in_dim: 48,
                out_dim: 48,
                patch_size: [1, 2, 2],
                freq_dim: 256,
                text_dim: 4096,
                text_len: 512,
                eps: 1e-6,
            },
            action: ActionConfig {
                dim: 1024,
                ffn_dim: 4096,
                num_layers: 30,
                state_dim: 14,
                action_dim: 14,
                num_actions: 16,
                num_registers: 4,
                freq_dim: 256,
                eps: 1e-6,
            },
            und: UndConfig { dim: 512, ffn_dim: 2048, num_layers: 30, vlm_dim: 2048, eps: 1e-5 },
            vlm: VlmConfig::motus_vlm(),
        }
    }

    /// Coupled layer groups (= layers of every expert).
    pub fn num_layers(&self) -> usize {
        self.video.num_layers
    }

    /// Heads of the joint attention (the video expert's).
    pub fn num_heads(&self) -> usize {
        self.video.num_heads
    }

    /// Channels per head of the joint attention.
    pub fn head_dim(&self) -> usize {
        self.video.dim / self.video.num_heads
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let v = &self.video;
        let positive = [
            ("video.dim", v.dim),
            ("video.ffn_dim", v.ffn_dim),
            ("video.num_heads", v.num_heads),
            ("video.num_layers", v.num_layers),
            ("video.in_dim", v.in_dim),
            ("video.out_dim", v.out_dim),
            ("video.patch_size[0]", v.patch_size[0]),
            ("video.patch_size[1]", v.patch_size[1]),
            ("video.patch_size[2]", v.patch_size[2]),
            ("video.freq_dim", v.freq_dim),
            ("video.text_dim", v.text_dim),
            ("video.text_len", v.text_len),
            ("action.dim", self.action.dim),
            ("action.ffn_dim", self.action.ffn_dim),
            ("action.state_dim", self.action.state_dim),
            ("action.action_dim", self.action.action_dim),
            ("action.num_actions", self.action.num_actions),
            ("action.freq_dim", self.action.freq_dim),
            ("und.dim", self.und.dim),
            ("und.ffn_dim", self.und.ffn_dim),
            ("und.vlm_dim", self.und.vlm_dim),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(invalid(field, value, "a positive integer"));
            }
        }
        if !v.dim.is_multiple_of(v.num_heads) {
            return Err(invalid("video.num_heads", v.num_heads, format!("a divisor of video.dim = {}", v.dim)));
        }
        if self.head_dim() % 2 == 1 {
            return Err(invalid("video.dim", v.dim, "an even head dim (dim / num_heads) for the RoPE pairs"));
        }
        for (field, freq) in [("video.freq_dim", v.freq_dim), ("action.freq_dim", self.action.freq_dim)] {
            if freq % 2 == 1 {
                return Err(invalid(field, freq, "an even number ([cos | sin] halves)"));
            }
        }
        for (field, layers) in [("action.num_layers", self.action.num_layers), ("und.num_layers", self.und.num_layers)]
        {
            if layers != v.num_layers {
                return Err(invalid(
                    field,
                    layers,
                    format!("video.num_layers = {} (one block per coupled group)", v.num_layers),
                ));
            }
        }
        for (field, eps) in [("video.eps", v.eps), ("action.eps", self.action.eps), ("und.eps", self.und.eps)] {
            if !(eps.is_finite() && eps > 0.0) {
                return Err(invalid(field, eps, "a finite value > 0"));
            }
        }
        self.vlm.validate().map_err(|e| vlm_error("vlm", e))?;
        if self.und.vlm_dim != self.vlm.text.hidden_size {
            return Err(invalid(
                "und.vlm_dim",
                self.und.vlm_dim,
                format!("vlm.text_config.hidden_size = {}", self.vlm.text.hidden_size),
            ));
        }
        Ok(())
    }

    /// Parses the `[model]` table of a model file (`models/motus.toml`) and validates it.
    pub fn from_model_file(text: &str) -> Result<Self, ConfigError> {
        let file: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        let model = file.get("model").cloned().ok_or_else(|| ConfigError::Toml("no [model] table".into()))?;
        let cfg: Config = model.try_into().map_err(|e: toml::de::Error| ConfigError::Toml(format!("[model]: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Builds the config of a golden `config.json` (official constructor arguments: the Wan
    /// `wan_config_json`, `ActionExpertConfig`, `UndExpertConfig`, `qwen3vl_config_json`: an HF
    /// Qwen3-VL `config.json`), for any size of the architecture, and validates it.
    pub fn from_golden_json(json: &Value) -> Result<Self, ConfigError> {
        let wan = Json::root(json).field("wan_config_json")?;
        let defaults = json.get("wan_defaults_not_in_config_json");
        let patch_size = match defaults.and_then(|d| d.get("patch_size")) {
            Some(p) => {
                let j = Json::at(p, "wan_defaults_not_in_config_json.patch_size");
                let dims = j.usize_list()?;
                <[usize; 3]>::try_from(dims.as_slice()).map_err(|_| j.invalid("3 numbers"))?
            }
            None => [1, 2, 2], // Wan's default
        };
        if let Some(d) = defaults {
            let d = Json::at(d, "wan_defaults_not_in_config_json");
            for flag in ["qk_norm", "cross_attn_norm"] {
                if d.value().get(flag).is_some() && !d.field(flag)?.bool()? {
                    return Err(d.field(flag)?.invalid("true (Motus's value)").into());
                }
            }
            if d.value().get("window_size").is_some() {
                let w = d.field("window_size")?;
                let values = w.value().as_array().map(|a| a.iter().filter_map(Value::as_i64).collect::<Vec<_>>());
                if values.as_deref() != Some(&[-1, -1]) {
                    return Err(w.invalid("[-1, -1] (only global attention is supported)").into());
                }
            }
        }
        let video = VideoConfig {
            dim: wan.field("dim")?.usize()?,
            ffn_dim: wan.field("ffn_dim")?.usize()?,
            num_heads: wan.field("num_heads")?.usize()?,
            num_layers: wan.field("num_layers")?.usize()?,
            in_dim: wan.field("in_dim")?.usize()?,
            out_dim: wan.field("out_dim")?.usize()?,
            patch_size,
            freq_dim: wan.field("freq_dim")?.usize()?,
            text_dim: wan.field("text_dim")?.usize()?,
            text_len: wan.field("text_len")?.usize()?,
            eps: wan.field("eps")?.f64()?,
        };
        let act = Json::root(json).field("ActionExpertConfig")?;
        if act.value().get("causal").is_some() && act.field("causal")?.bool()? {
            return Err(act.field("causal")?.invalid("false (Motus's action expert is not causal)").into());
        }
        let chunk = act.field("chunk_size")?;
        let chunk_size = chunk.usize()?;
        if chunk_size < 2 {
            return Err(chunk.invalid("the state token plus at least one action").into());
        }
        let action = ActionConfig {
            dim: act.field("dim")?.usize()?,
            ffn_dim: act.field("ffn_dim")?.usize()?,
            num_layers: act.field("num_layers")?.usize()?,
            state_dim: act.field("state_dim")?.usize()?,
            action_dim: act.field("action_dim")?.usize()?,
            num_actions: chunk_size - 1,
            num_registers: act.field("num_registers")?.usize()?,
            freq_dim: if act.value().get("freq_dim").is_some() { act.field("freq_dim")?.usize()? } else { 256 },
            eps: act.field("eps")?.f64()?,
        };
        if act.value().get("video_feature_dim").is_some() {
            let f = act.field("video_feature_dim")?;
            if f.usize()? != video.dim {
                return Err(f.invalid(&format!("the video width {}", video.dim)).into());
            }
        }
        let und_json = Json::root(json).field("UndExpertConfig")?;
        if und_json.value().get("vlm_projector_type").is_some() {
            let p = und_json.field("vlm_projector_type")?;
            if p.value().as_str() != Some("mlp3x_silu") {
                return Err(p.invalid("\"mlp3x_silu\"").into());
            }
        }
        let und = UndConfig {
            dim: und_json.field("dim")?.usize()?,
            ffn_dim: und_json.field("ffn_dim")?.usize()?,
            num_layers: und_json.field("num_layers")?.usize()?,
            vlm_dim: und_json.field("vlm_input_dim")?.usize()?,
            eps: und_json.field("eps")?.f64()?,
        };
        let qwen = Json::root(json).field("qwen3vl_config_json")?;
        // the official model holds its rotary frequencies in bf16 (built in bf16, cast to f32)
        let vlm =
            VlmConfig::from_hf_json(qwen.value()).map_err(|e| vlm_error(qwen.path(), e))?.with_inv_freq(InvFreq::Bf16);
        let cfg = Self { video, action, und, vlm };
        cfg.validate()?;
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_size_is_valid_and_derives_head_space() {
        let cfg = Config::robotwin2();
        cfg.validate().unwrap();
        assert_eq!((cfg.num_layers(), cfg.num_heads(), cfg.head_dim()), (30, 24, 128));
        assert_eq!(cfg.action.num_tokens(), 21);
        assert_eq!(cfg.action.pos_len(), 22);
    }

    #[test]
    fn validation_names_the_field() {
        let field = |cfg: Config| match cfg.validate() {
            Err(ConfigError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid field, got {other:?}"),
        };
        let mut c = Config::robotwin2();
        c.video.num_heads = 25;
        assert_eq!(field(c), "video.num_heads");
        let mut c = Config::robotwin2();
        c.action.num_layers = 29;
        assert_eq!(field(c), "action.num_layers");
        let mut c = Config::robotwin2();
        c.und.eps = 0.0;
        assert_eq!(field(c), "und.eps");
        let mut c = Config::robotwin2();
        c.und.vlm_dim = 1024;
        assert_eq!(field(c), "und.vlm_dim");
        let mut c = Config::robotwin2();
        c.video.dim = 24 * 3;
        assert_eq!(field(c), "video.dim");
        let mut c = Config::robotwin2();
        c.vlm.vision.deepstack_visual_indexes = vec![5, 30];
        assert_eq!(field(c), "vlm.vision_config.deepstack_visual_indexes");
    }

    #[test]
    fn json_roundtrip() {
        let cfg = Config::robotwin2();
        let text = serde_json::to_string(&cfg).unwrap();
        assert_eq!(serde_json::from_str::<Config>(&text).unwrap(), cfg);
        let bad = text.replace("\"num_registers\"", "\"registers\"");
        assert!(serde_json::from_str::<Config>(&bad).unwrap_err().to_string().contains("registers"));
    }

    #[test]
    fn golden_json_errors_name_the_path() {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/motus/config.json"))
                .unwrap();
        let mut json: Value = serde_json::from_str(&text).unwrap();
        json["ActionExpertConfig"]["num_registers"] = Value::from("four");
        let err = Config::from_golden_json(&json).unwrap_err();
        assert!(matches!(&err, ConfigError::Json(e) if e.path == "ActionExpertConfig.num_registers"), "{err}");
        json["ActionExpertConfig"].as_object_mut().unwrap().remove("num_registers");
        let err = Config::from_golden_json(&json).unwrap_err();
        assert_eq!(err.to_string(), "config.json: config field `ActionExpertConfig.num_registers`: missing");
    }
}
