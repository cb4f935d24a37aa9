//! The umT5 encoder config (spec encoders §1, "umT5-XXL"): the arguments of Wan's `T5Encoder`
//! (`wan/modules/t5.py`) under Wan's names.
//!
//! [`Config::umt5_xxl`] is the released encoder of Fast-WAM and Motus; [`Config::from_golden_json`]
//! builds any small config of the architecture from a Hugging Face `UMT5Config` `config.json`
//! (the golden folder's). Every constructor validates; an error names the offending field
//! (Hugging Face spelling for JSON fields).

use serde_json::Value;

/// An invalid or incomplete config; `field` names the bad value (`config.json` spelling).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    #[error("config field `{field}` is missing")]
    Missing { field: String },
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { field: field.to_string(), reason: reason.into() }
}

/// The architecture of a umT5 encoder (Wan `T5Encoder`, `shared_pos = False`).
///
/// Fixed by the architecture, not configurable: gated tanh-GELU FFN, T5 RMSNorm (no mean, no
/// bias), no bias on any Linear, no 1/√d attention scaling, unscaled embeddings, bidirectional
/// relative-position buckets, and one relative-position table **per layer**.
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    /// Vocabulary size (`vocab_size`), rows of `token_embedding`.
    pub vocab: usize,
    /// Model width (`d_model`).
    pub dim: usize,
    /// Attention width `num_heads · head_dim` (`num_heads · d_kv`).
    pub dim_attn: usize,
    /// FFN width (`d_ff`).
    pub dim_ffn: usize,
    pub num_heads: usize,
    pub num_layers: usize,
    /// Relative-position buckets (`relative_attention_num_buckets`), half per direction.
    pub num_buckets: usize,
    /// Distance at which the logarithmic buckets saturate (`relative_attention_max_distance`).
    pub max_distance: usize,
    /// RMSNorm epsilon (`layer_norm_epsilon`).
    pub eps: f64,
}

impl Config {
    /// Wan's `umt5_xxl` encoder (`models_t5_umt5-xxl-enc-bf16.pth`), spec encoders §1:
    /// vocab 256384, dim 4096, 64 heads × 64, FFN 10240, 24 layers, 32 buckets, max distance 128.
    pub fn umt5_xxl() -> Self {
        Self {
            vocab: 256_384,
            dim: 4096,
            dim_attn: 4096,
            dim_ffn: 10_240,
            num_heads: 64,
            num_layers: 24,
            num_buckets: 32,
            max_distance: 128,
            eps: 1e-6,
        }
    }

    /// Channels per head.
    pub fn head_dim(&self) -> usize {
        self.dim_attn / self.num_heads
    }

    /// A config from a Hugging Face `UMT5Config` dict (`model_type` `umt5`). The fields that
    /// select behaviour this encoder does not have are checked, not ignored: `feed_forward_proj`
    /// must be `gated-gelu`, `dense_act_fn` `gelu_new` (tanh GELU), `scalable_attention` false.
    /// Decoder-only and training fields (`num_decoder_layers`, `dropout_rate`, ...) are unused.
    pub fn from_golden_json(json: &Value) -> Result<Self, ConfigError> {
        let model_type = str_field(json, "model_type")?;
        if model_type != "umt5" {
            let why = if model_type == "t5" { " (classic T5 shares one position table; use T5Encoder)" } else { "" };
            return Err(invalid("model_type", format!("`{model_type}` is not `umt5`{why}")));
        }
        let proj = str_field(json, "feed_forward_proj")?;
        if proj != "gated-gelu" {
            return Err(invalid(
                "feed_forward_proj",
                format!("`{proj}`: umT5 has a gated tanh-GELU FFN (`gated-gelu`)"),
            ));
        }
        if let Some(act) = json.get("dense_act_fn") {
            if act.as_str() != Some("gelu_new") {
                return Err(invalid("dense_act_fn", format!("{act}: only `gelu_new` (tanh GELU) is umT5's")));
            }
        }
        if json.get("scalable_attention").and_then(Value::as_bool) == Some(true) {
            return Err(invalid("scalable_attention", "true: umT5 attention is not scaled"));
        }
        let num_heads = usize_field(json, "num_heads")?;
        let cfg = Self {
            vocab: usize_field(json, "vocab_size")?,
            dim: usize_field(json, "d_model")?,
            dim_attn: num_heads * usize_field(json, "d_kv")?,
            dim_ffn: usize_field(json, "d_ff")?,
            num_heads,
            num_layers: usize_field(json, "num_layers")?,
            num_buckets: usize_field(json, "relative_attention_num_buckets")?,
            max_distance: match json.get("relative_attention_max_distance") {
                None => 128,
                Some(_) => usize_field(json, "relative_attention_max_distance")?,
            },
            eps: json
                .get("layer_norm_epsilon")
                .ok_or_else(|| ConfigError::Missing { field: "layer_norm_epsilon".into() })?
                .as_f64()
                .ok_or_else(|| invalid("layer_norm_epsilon", "not a number"))?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the sizes; errors name the `config.json` field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("vocab_size", self.vocab),
            ("d_model", self.dim),
            ("num_heads", self.num_heads),
            ("d_kv", self.dim_attn),
            ("d_ff", self.dim_ffn),
            ("num_layers", self.num_layers),
        ];
        if let Some((field, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(invalid(field, "must be positive"));
        }
        if !self.dim_attn.is_multiple_of(self.num_heads) {
            return Err(invalid(
                "d_kv",
                format!("attention width {} is not split by {} heads", self.dim_attn, self.num_heads),
            ));
        }
        // bidirectional: half the buckets per direction, half of those exact (spec encoders §1)
        if self.num_buckets < 4 || !self.num_buckets.is_multiple_of(4) {
            return Err(invalid(
                "relative_attention_num_buckets",
                format!("{}: need a multiple of 4", self.num_buckets),
            ));
        }
        if self.max_distance <= self.num_buckets / 4 {
            return Err(invalid(
                "relative_attention_max_distance",
                format!("{} must exceed the {} exact positions", self.max_distance, self.num_buckets / 4),
            ));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(invalid("layer_norm_epsilon", format!("{} is not a positive number", self.eps)));
        }
        Ok(())
    }
}

fn str_field<'a>(json: &'a Value, field: &str) -> Result<&'a str, ConfigError> {
    json.get(field)
        .ok_or_else(|| ConfigError::Missing { field: field.into() })?
        .as_str()
        .ok_or_else(|| invalid(field, "not a string"))
}

fn usize_field(json: &Value, field: &str) -> Result<usize, ConfigError> {
    let value = json.get(field).ok_or_else(|| ConfigError::Missing { field: field.into() })?;
    value
        .as_u64()
        .and_then(|v| usize::try_from(v).ok())
        .ok_or_else(|| invalid(field, format!("{value} is not a non-negative integer")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn tiny() -> Value {
        json!({
            "model_type": "umt5", "vocab_size": 512, "d_model": 64, "d_kv": 16, "d_ff": 128,
            "num_heads": 4, "num_layers": 3, "relative_attention_num_buckets": 32,
            "relative_attention_max_distance": 128, "layer_norm_epsilon": 1e-6,
            "feed_forward_proj": "gated-gelu", "dense_act_fn": "gelu_new", "scalable_attention": false
        })
    }

    #[test]
    fn golden_style_json() {
        let cfg = Config::from_golden_json(&tiny()).unwrap();
        assert_eq!((cfg.dim, cfg.dim_attn, cfg.head_dim(), cfg.dim_ffn, cfg.num_layers), (64, 64, 16, 128, 3));
        assert_eq!((cfg.num_buckets, cfg.max_distance, cfg.eps), (32, 128, 1e-6));
        Config::umt5_xxl().validate().unwrap();
        assert_eq!(Config::umt5_xxl().head_dim(), 64);
    }

    #[test]
    fn errors_name_the_field() {
        let with = |k: &str, v: Value| {
            let mut j = tiny();
            j[k] = v;
            Config::from_golden_json(&j).unwrap_err().to_string()
        };
        assert!(with("model_type", json!("t5")).contains("`model_type`"));
        assert!(with("feed_forward_proj", json!("relu")).contains("`feed_forward_proj`"));
        assert!(with("dense_act_fn", json!("gelu")).contains("`dense_act_fn`"));
        assert!(with("scalable_attention", json!(true)).contains("`scalable_attention`"));
        assert!(with("num_heads", json!(0)).contains("`num_heads`"));
        assert!(with("d_kv", json!(-1)).contains("`d_kv`"));
        assert!(with("relative_attention_num_buckets", json!(30)).contains("`relative_attention_num_buckets`"));
        assert!(with("relative_attention_max_distance", json!(4)).contains("`relative_attention_max_distance`"));
        let mut j = tiny();
        j.as_object_mut().unwrap().remove("d_ff");
        assert_eq!(Config::from_golden_json(&j).unwrap_err(), ConfigError::Missing { field: "d_ff".into() });
        // absent max distance: the HF / Wan default 128
        let mut j = tiny();
        j.as_object_mut().unwrap().remove("relative_attention_max_distance");
        assert_eq!(Config::from_golden_json(&j).unwrap().max_distance, 128);
    }
}
