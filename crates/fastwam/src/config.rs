//! Architecture configuration of Fast-WAM-IDM (spec §1): the video expert, the action expert,
//! the wrapper (proprio encoder, samplers) and the input sizes of a deployment.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use wamachine_core::json::{Json, JsonError};

/// A configuration value that is missing, malformed or outside what the architecture allows.
/// `field` is the dotted path of the offending value (e.g. `video_dit_config.num_heads`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A golden `config.json` lacks a field or holds one of the wrong type.
    #[error("config.json: {0}")]
    Json(#[from] JsonError),
    #[error("config `{field}` = {value}: {reason}")]
    Invalid { field: String, value: String, reason: String },
    #[error("model file: {0}")]
    Toml(String),
}

fn invalid(field: &str, value: impl std::fmt::Display, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { field: field.to_string(), value: value.to_string(), reason: reason.into() }
}

/// The video expert (`WanVideoDiT`, spec §1.1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoConfig {
    pub num_layers: usize,
    /// Residual width D.
    pub hidden_dim: usize,
    pub num_heads: usize,
    pub head_dim: usize,
    pub ffn_dim: usize,
    /// Width of the sinusoidal timestep features.
    pub freq_dim: usize,
    /// Width of the context tokens (umT5 output).
    pub text_dim: usize,
    /// Latent channels in / out.
    pub in_dim: usize,
    pub out_dim: usize,
    /// Patch size (t, h, w).
    pub patch_size: [usize; 3],
    pub eps: f64,
}

/// The action expert (`ActionDiT`, spec §1.2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    pub num_layers: usize,
    /// Residual width D_a.
    pub hidden_dim: usize,
    pub num_heads: usize,
    pub head_dim: usize,
    pub ffn_dim: usize,
    pub freq_dim: usize,
    pub text_dim: usize,
    /// Action width (input and output).
    pub action_dim: usize,
    pub eps: f64,
}

/// The flow-matching samplers of both branches (spec §5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    pub num_inference_steps: usize,
    pub video_shift: f64,
    pub action_shift: f64,
}

/// Token counts of a deployment (spec §6.3): latent `T × H × W` (channels = `video.in_dim`),
/// action chunk length and text context length (the proprio token comes on top).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sizes {
    pub latent_frames: usize,
    pub latent_height: usize,
    pub latent_width: usize,
    pub action_horizon: usize,
    pub text_len: usize,
}

/// Fast-WAM-IDM: both experts, the proprio encoder, the samplers and the input sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub video: VideoConfig,
    pub action: ActionConfig,
    /// Proprio state width (proprio_encoder: proprio_dim → text_dim).
    pub proprio_dim: usize,
    pub sampler: SamplerConfig,
    pub sizes: Sizes,
}

impl Config {
    /// The full-size model as used for LIBERO (spec §1, §6.3): Wan2.2-TI2V-5B video expert,
    /// 1 B action expert, 294 video + 32 action tokens, 128 + 1 context tokens.
    pub fn libero() -> Self {
        Self {
            video: VideoConfig {
                num_layers: 30,
                hidden_dim: 3072,
                num_heads: 24,
                head_dim: 128,
                ffn_dim: 14336,
                freq_dim: 256,
                text_dim: 4096,
                in_dim: 48,
                out_dim: 48,
                patch_size: [1, 2, 2],
                eps: 1e-6,
            },
            action: ActionConfig {
                num_layers: 30,
                hidden_dim: 1024,
                num_heads: 24,
                head_dim: 128,
                ffn_dim: 4096,
                freq_dim: 256,
                text_dim: 4096,
                action_dim: 7,
                eps: 1e-6,
            },
            proprio_dim: 8,
            sampler: SamplerConfig { num_inference_steps: 10, video_shift: 5.0, action_shift: 5.0 },
            sizes: Sizes { latent_frames: 3, latent_height: 14, latent_width: 28, action_horizon: 32, text_len: 128 },
        }
    }

    /// Builds the configuration from a golden `config.json` (constructor arguments of the
    /// official `WanVideoDiT`, `ActionDiT` and `FastWAMIDM`, plus the recorded input sizes).
    /// Flags this runtime does not implement must have the value of the released model; each
    /// error names the offending field.
    pub fn from_golden_json(json: &Value) -> Result<Self, ConfigError> {
        let root = Json::root(json);
        let v = section(&root, "video_dit_config")?;
        for (flag, want) in [
            ("has_image_input", false),
            ("seperated_timestep", true),
            ("require_clip_embedding", false),
            ("require_vae_embedding", false),
            ("fuse_vae_embedding_in_latents", true),
            ("action_conditioned", false),
            ("has_image_pos_emb", false),
            ("has_ref_conv", false),
            ("add_control_adapter", false),
        ] {
            expect_bool(&v, flag, want)?;
        }
        expect_str(&v, "video_attention_mask_mode", "first_frame_causal")?;
        let patch = usize_array::<3>(&v, "patch_size")?;
        let video = VideoConfig {
            num_layers: v.field("num_layers")?.usize()?,
            hidden_dim: v.field("hidden_dim")?.usize()?,
            num_heads: v.field("num_heads")?.usize()?,
            head_dim: v.field("attn_head_dim")?.usize()?,
            ffn_dim: v.field("ffn_dim")?.usize()?,
            freq_dim: v.field("freq_dim")?.usize()?,
            text_dim: v.field("text_dim")?.usize()?,
            in_dim: v.field("in_dim")?.usize()?,
            out_dim: v.field("out_dim")?.usize()?,
            patch_size: patch,
            eps: v.field("eps")?.f64()?,
        };
        let a = section(&root, "action_dit_config")?;
        let action = ActionConfig {
            num_layers: a.field("num_layers")?.usize()?,
            hidden_dim: a.field("hidden_dim")?.usize()?,
            num_heads: a.field("num_heads")?.usize()?,
            head_dim: a.field("attn_head_dim")?.usize()?,
            ffn_dim: a.field("ffn_dim")?.usize()?,
            freq_dim: a.field("freq_dim")?.usize()?,
            text_dim: a.field("text_dim")?.usize()?,
            action_dim: a.field("action_dim")?.usize()?,
            eps: a.field("eps")?.f64()?,
        };
        let m = section(&root, "mot")?;
        let order = m.field("mixtures_order")?.value();
        if order != &serde_json::json!(["video", "action"]) {
            return Err(invalid("mot.mixtures_order", order, "must be [\"video\", \"action\"]"));
        }
        let w = section(&root, "fastwam")?;
        expect_str(&w, "cls", "FastWAMIDM")?;
        let text_dim = w.field("text_dim")?.usize()?;
        if text_dim != video.text_dim || text_dim != action.text_dim {
            return Err(invalid(
                "fastwam.text_dim",
                text_dim,
                format!("must equal both experts' text_dim ({} / {})", video.text_dim, action.text_dim),
            ));
        }
        let train = w.field("video_num_train_timesteps")?;
        if train.usize()? != 1000 || w.field("action_num_train_timesteps")?.usize()? != 1000 {
            let reason = "only 1000 train timesteps (t = 1000·σ) are supported";
            return Err(invalid("fastwam.video_num_train_timesteps", train.value(), reason));
        }
        let sigma_shift = w.field("sigma_shift_override")?.value();
        if !sigma_shift.is_null() {
            return Err(invalid("fastwam.sigma_shift_override", sigma_shift, "must be null"));
        }
        let cfg_scale = w.field("text_cfg_scale")?.f64()?;
        if cfg_scale != 1.0 {
            return Err(invalid(
                "fastwam.text_cfg_scale",
                cfg_scale,
                "classifier-free guidance is not used (must be 1.0)",
            ));
        }
        let sampler = SamplerConfig {
            num_inference_steps: w.field("num_inference_steps")?.usize()?,
            video_shift: w.field("video_infer_shift")?.f64()?,
            action_shift: w.field("action_infer_shift")?.f64()?,
        };
        let d = section(&root, "derived")?;
        let latent = usize_array::<5>(&d, "latent_shape")?;
        if latent[1] != video.in_dim {
            return Err(invalid(
                "derived.latent_shape",
                format!("{latent:?}"),
                format!("channel dim must equal video in_dim {}", video.in_dim),
            ));
        }
        let inputs = section(&root, "inputs")?;
        let sizes = Sizes {
            latent_frames: latent[2],
            latent_height: latent[3],
            latent_width: latent[4],
            action_horizon: inputs.field("action_horizon")?.usize()?,
            text_len: inputs.field("text_len")?.usize()?,
        };
        let cfg = Self { video, action, proprio_dim: w.field("proprio_dim")?.usize()?, sampler, sizes };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses the `[model]` table of a `models/fastwam.toml` model file.
    pub fn from_model_toml(text: &str) -> Result<Self, ConfigError> {
        #[derive(Deserialize)]
        struct File {
            model: Config,
        }
        let file: File = toml::from_str(text).map_err(|e| ConfigError::Toml(e.to_string()))?;
        file.model.validate()?;
        Ok(file.model)
    }

    /// Checks the constraints the architecture puts on the numbers (spec §1–§2).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let (v, a) = (&self.video, &self.action);
        for (field, value) in [
            ("video.num_layers", v.num_layers),
            ("video.hidden_dim", v.hidden_dim),
            ("video.num_heads", v.num_heads),
            ("video.head_dim", v.head_dim),
            ("video.ffn_dim", v.ffn_dim),
            ("video.text_dim", v.text_dim),
            ("video.in_dim", v.in_dim),
            ("video.out_dim", v.out_dim),
            ("action.hidden_dim", a.hidden_dim),
            ("action.ffn_dim", a.ffn_dim),
            ("action.action_dim", a.action_dim),
            ("proprio_dim", self.proprio_dim),
            ("sampler.num_inference_steps", self.sampler.num_inference_steps),
            ("sizes.latent_frames", self.sizes.latent_frames),
            ("sizes.latent_height", self.sizes.latent_height),
            ("sizes.latent_width", self.sizes.latent_width),
            ("sizes.action_horizon", self.sizes.action_horizon),
        ] {
            if value == 0 {
                return Err(invalid(field, value, "must be > 0"));
            }
        }
        for (field, value) in [("video.freq_dim", v.freq_dim), ("action.freq_dim", a.freq_dim)] {
            if value == 0 || value % 2 != 0 {
                return Err(invalid(field, value, "must be even and > 0 (cos | sin halves)"));
            }
        }
        // spec §4.3: one attention over both experts' heads, per layer
        if a.num_layers != v.num_layers {
            return Err(invalid(
                "action.num_layers",
                a.num_layers,
                format!("must equal video.num_layers {}", v.num_layers),
            ));
        }
        if a.num_heads != v.num_heads {
            return Err(invalid(
                "action.num_heads",
                a.num_heads,
                format!("must equal video.num_heads {}", v.num_heads),
            ));
        }
        if a.head_dim != v.head_dim {
            return Err(invalid("action.head_dim", a.head_dim, format!("must equal video.head_dim {}", v.head_dim)));
        }
        if a.text_dim != v.text_dim {
            return Err(invalid("action.text_dim", a.text_dim, format!("must equal video.text_dim {}", v.text_dim)));
        }
        // spec §2 (RoPE): chunks d − 2⌊d/3⌋, ⌊d/3⌋, ⌊d/3⌋ real dims, each of whole pairs
        let d = v.head_dim;
        if d % 2 != 0 || (d / 3) % 2 != 0 || d / 3 == 0 {
            return Err(invalid("video.head_dim", d, "must be even with ⌊head_dim/3⌋ even and > 0 (3-D RoPE split)"));
        }
        if v.patch_size.contains(&0) || v.patch_size[0] != 1 {
            return Err(invalid(
                "video.patch_size",
                format!("{:?}", v.patch_size),
                "must be > 0 with temporal patch 1 (latent frame 0 is the clean observation, spec §4.1)",
            ));
        }
        if v.out_dim != v.in_dim {
            return Err(invalid(
                "video.out_dim",
                v.out_dim,
                format!("must equal video.in_dim {} (the velocity updates the latent)", v.in_dim),
            ));
        }
        for (field, size, p) in [
            ("sizes.latent_frames", self.sizes.latent_frames, v.patch_size[0]),
            ("sizes.latent_height", self.sizes.latent_height, v.patch_size[1]),
            ("sizes.latent_width", self.sizes.latent_width, v.patch_size[2]),
        ] {
            if size % p != 0 {
                return Err(invalid(field, size, format!("must be divisible by the patch size {p}")));
            }
        }
        for (field, eps) in [("video.eps", v.eps), ("action.eps", a.eps)] {
            if !(eps.is_finite() && eps > 0.0) {
                return Err(invalid(field, eps, "must be finite and > 0"));
            }
        }
        for (field, shift) in
            [("sampler.video_shift", self.sampler.video_shift), ("sampler.action_shift", self.sampler.action_shift)]
        {
            if !(shift.is_finite() && shift > 0.0) {
                return Err(invalid(field, shift, "must be finite and > 0"));
            }
        }
        Ok(())
    }

    /// Video tokens per latent frame `(H/ph)·(W/pw)` at the configured sizes.
    pub fn video_tokens_per_frame(&self) -> usize {
        let p = self.video.patch_size;
        (self.sizes.latent_height / p[1]) * (self.sizes.latent_width / p[2])
    }

    /// Video tokens `(T/pt)·(H/ph)·(W/pw)` at the configured sizes.
    pub fn video_tokens(&self) -> usize {
        self.sizes.latent_frames / self.video.patch_size[0] * self.video_tokens_per_frame()
    }
}

impl VideoConfig {
    /// Attention width A = heads × head_dim.
    pub fn attn_dim(&self) -> usize {
        self.num_heads * self.head_dim
    }

    /// Patch volume pt·ph·pw.
    pub fn patch_volume(&self) -> usize {
        self.patch_size.iter().product()
    }
}

impl ActionConfig {
    /// Attention width A = heads × head_dim (equal to the video expert's).
    pub fn attn_dim(&self) -> usize {
        self.num_heads * self.head_dim
    }
}

/// The object `name` of the golden `config.json`.
fn section<'a>(root: &Json<'a>, name: &str) -> Result<Json<'a>, JsonError> {
    let section = root.field(name)?;
    if section.value().is_object() {
        Ok(section)
    } else {
        Err(section.invalid("an object"))
    }
}

/// `key` of `section`: exactly `N` non-negative integers.
fn usize_array<const N: usize>(section: &Json, key: &str) -> Result<[usize; N], ConfigError> {
    let j = section.field(key)?;
    let items = j.usize_list()?;
    <[usize; N]>::try_from(items.as_slice()).map_err(|_| invalid(j.path(), j.value(), format!("must have {N} entries")))
}

/// `key` of `section` must be `want`, the released model's value.
fn expect_bool(section: &Json, key: &str, want: bool) -> Result<(), ConfigError> {
    let j = section.field(key)?;
    let got = j.bool()?;
    if got == want {
        Ok(())
    } else {
        Err(invalid(j.path(), got, format!("only {want} is supported (the released Fast-WAM-IDM)")))
    }
}

/// `key` of `section` must be `want`.
fn expect_str(section: &Json, key: &str, want: &str) -> Result<(), ConfigError> {
    let j = section.field(key)?;
    let got = j.str()?;
    if got == want {
        Ok(())
    } else {
        Err(invalid(j.path(), got, format!("only `{want}` is supported")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn golden_json() -> Value {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/fastwam/config.json");
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    #[test]
    fn golden_config_sizes() {
        let cfg = Config::from_golden_json(&golden_json()).unwrap();
        assert_eq!(
            (cfg.video.num_layers, cfg.video.hidden_dim, cfg.video.num_heads, cfg.video.head_dim),
            (4, 64, 2, 32)
        );
        assert_eq!((cfg.action.hidden_dim, cfg.action.ffn_dim, cfg.action.action_dim), (32, 128, 7));
        assert_eq!((cfg.sizes.latent_frames, cfg.sizes.latent_height, cfg.sizes.latent_width), (3, 4, 8));
        assert_eq!((cfg.sizes.action_horizon, cfg.sizes.text_len, cfg.proprio_dim), (8, 6, 8));
        assert_eq!((cfg.video_tokens(), cfg.video_tokens_per_frame()), (24, 8));
        assert_eq!(cfg.sampler, SamplerConfig { num_inference_steps: 10, video_shift: 5.0, action_shift: 5.0 });
    }

    #[test]
    fn full_size_token_counts() {
        let cfg = Config::libero();
        cfg.validate().unwrap();
        assert_eq!((cfg.video_tokens(), cfg.video_tokens_per_frame()), (294, 98));
        assert_eq!(cfg.video.attn_dim(), 3072);
        assert_eq!(cfg.action.attn_dim(), 3072);
    }

    #[test]
    fn errors_name_the_field() {
        let cases: [(&str, &str, Value, &str); 4] = [
            (
                "video_dit_config",
                "video_attention_mask_mode",
                "full".into(),
                "video_dit_config.video_attention_mask_mode",
            ),
            ("video_dit_config", "seperated_timestep", false.into(), "video_dit_config.seperated_timestep"),
            ("action_dit_config", "num_heads", 4.into(), "action.num_heads"),
            ("fastwam", "text_cfg_scale", 2.0.into(), "fastwam.text_cfg_scale"),
        ];
        for (section, key, value, field) in cases {
            let mut json = golden_json();
            json[section][key] = value;
            let err = Config::from_golden_json(&json).unwrap_err().to_string();
            assert!(err.contains(&format!("`{field}`")), "{err}");
        }
        // head dim 40: ⌊40/3⌋ = 13 real dims per spatial RoPE chunk is not whole pairs
        let mut json = golden_json();
        json["video_dit_config"]["attn_head_dim"] = 40.into();
        json["action_dit_config"]["attn_head_dim"] = 40.into();
        let err = Config::from_golden_json(&json).unwrap_err().to_string();
        assert!(err.contains("`video.head_dim` = 40"), "{err}");
        let mut json = golden_json();
        json["action_dit_config"].as_object_mut().unwrap().remove("ffn_dim");
        let err = Config::from_golden_json(&json).unwrap_err().to_string();
        assert!(err.contains("`action_dit_config.ffn_dim`"), "{err}");
        let mut json = golden_json();
        json["inputs"]["text_len"] = "six".into();
        let err = Config::from_golden_json(&json).unwrap_err();
        assert!(matches!(&err, ConfigError::Json(e) if e.path == "inputs.text_len"), "{err}");
    }

    #[test]
    fn model_file_is_the_full_size_config() {
        let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/fastwam.toml")).unwrap();
        assert_eq!(Config::from_model_toml(&text).unwrap(), Config::libero());
        // serde round trip through TOML and JSON
        let toml_text = toml::to_string(&Config::libero()).unwrap();
        assert_eq!(toml::from_str::<Config>(&toml_text).unwrap(), Config::libero());
        let json = serde_json::to_string(&Config::libero()).unwrap();
        assert_eq!(serde_json::from_str::<Config>(&json).unwrap(), Config::libero());
    }

    #[test]
    fn toml_validation_names_field() {
        let mut cfg = Config::libero();
        cfg.sizes.latent_width = 27;
        let text = format!(
            "[model]\n{}",
            toml::to_string(&cfg)
                .unwrap()
                .replace("[video]", "[model.video]")
                .replace("[action]", "[model.action]")
                .replace("[sampler]", "[model.sampler]")
                .replace("[sizes]", "[model.sizes]")
        );
        let err = Config::from_model_toml(&text).unwrap_err().to_string();
        assert!(err.contains("`sizes.latent_width`"), "{err}");
    }
}
