//! The model config: architecture (spec §1), LIBERO latent layout (§6) and sampler (§5).
//!
//! [`Config::libero_2b`] is the released LIBERO model; [`Config::from_golden_json`] builds any
//! small config of the architecture from a golden `config.json`; the `[model]` table of
//! `models/cosmos.toml` is the serde form of [`Config::libero_2b`]. Every constructor validates,
//! and a validation error names the offending field.

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use wamachine_core::json::{Json, JsonError};
use wamachine_solver::{KarrasConfig, SchedulePrecision};

use crate::libero::Layout;

/// An invalid or incomplete config; `field` is the dotted path of the bad value.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    #[error("config field `{field}` is missing")]
    Missing { field: String },
    /// A golden `config.json` lacks a field or holds one of the wrong type.
    #[error("config.json: {0}")]
    Json(#[from] JsonError),
    #[error("model file {path}: {reason}")]
    File { path: String, reason: String },
}

pub(crate) fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { field: field.to_string(), reason: reason.into() }
}

/// Precision of the RoPE exponent buffers `dim_{spatial,temporal}_range` (spec §3.6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RopeBuffers {
    /// Exact float32 exponents `2j/dim` (the golden small model).
    F32,
    /// Exponents rounded to bf16, as the official net (cast to bf16 before training and
    /// inference) uses them; the released LIBERO weights were trained with these frequencies.
    Bf16,
}

/// Sampler settings (spec §5): Karras σ schedule with a final clean call, RES 2ab.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    pub sigma_max: f64,
    pub sigma_min: f64,
    pub rho: f64,
    /// DiT calls per native replan, the clean call included (LIBERO: 5).
    pub num_stages: usize,
    /// Seed of the official initial noise (`RandomState(seed).standard_normal`, LIBERO: 195).
    pub noise_seed: u32,
}

impl SamplerConfig {
    /// The solver crate's Karras config (σ and time inputs in the goldens' float32 arithmetic).
    pub fn karras(&self) -> KarrasConfig {
        KarrasConfig {
            sigma_max: self.sigma_max,
            sigma_min: self.sigma_min,
            rho: self.rho,
            num_stages: self.num_stages,
            precision: SchedulePrecision::F32,
        }
    }

    fn validate(&self) -> Result<(), ConfigError> {
        self.karras().schedule().map(drop).map_err(|e| invalid("sampler", e.to_string()))
    }
}

/// The per-axis RoPE split of a head (spec §1, §3.1 step 5), derived from the head dim.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RopeSplit {
    /// Channels of the t / h / w axes (`dim_t + dim_h + dim_w = head_dim`).
    pub dim_t: usize,
    pub dim_h: usize,
    pub dim_w: usize,
    /// NTK-scaled bases `θ_a = 10000·ratio_a^(dim_a/(dim_a − 2))`.
    pub theta_t: f64,
    pub theta_h: f64,
    pub theta_w: f64,
}

/// Cosmos-Predict2 `MinimalV1LVGDiT` hyper-parameters plus the LIBERO layout and sampler.
///
/// Fixed by the architecture and not configurable: bias-free linears, LayerNorm/RMSNorm eps
/// 1e-6, AdaLN-LoRA, condition-mask and padding-mask input channels, 3-D RoPE without fps
/// modulation, no absolute position embedding, timestep scale 1, GELU-erf MLP.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Latent channels C entering the net (before the two mask channels).
    pub in_channels: usize,
    pub out_channels: usize,
    pub patch_spatial: usize,
    /// Must be 1 (one latent frame per token frame; per-frame timesteps).
    pub patch_temporal: usize,
    /// D.
    pub model_channels: usize,
    /// L.
    pub num_blocks: usize,
    pub num_heads: usize,
    pub mlp_ratio: f64,
    pub adaln_lora_dim: usize,
    /// Width of the text context (T5-11B: 1024).
    pub crossattn_emb_channels: usize,
    /// Largest latent height / width / frame count the RoPE buffers cover.
    pub max_img_h: usize,
    pub max_img_w: usize,
    pub max_frames: usize,
    pub rope_t_extrapolation_ratio: f64,
    pub rope_h_extrapolation_ratio: f64,
    pub rope_w_extrapolation_ratio: f64,
    pub rope_buffers: RopeBuffers,
    pub layout: Layout,
    pub sampler: SamplerConfig,
}

impl Config {
    /// Cosmos-Policy-LIBERO-Predict2-2B (spec §1, §5, §6): 28 blocks × 2048 channels, 16 heads,
    /// 1,956,413,440 parameters.
    pub fn libero_2b() -> Self {
        Self {
            in_channels: 16,
            out_channels: 16,
            patch_spatial: 2,
            patch_temporal: 1,
            model_channels: 2048,
            num_blocks: 28,
            num_heads: 16,
            mlp_ratio: 4.0,
            adaln_lora_dim: 256,
            crossattn_emb_channels: 1024,
            max_img_h: 240,
            max_img_w: 240,
            max_frames: 128,
            rope_t_extrapolation_ratio: 1.0,
            rope_h_extrapolation_ratio: 3.0,
            rope_w_extrapolation_ratio: 3.0,
            rope_buffers: RopeBuffers::Bf16,
            layout: Layout::libero(),
            sampler: SamplerConfig { sigma_max: 80.0, sigma_min: 4.0, rho: 7.0, num_stages: 5, noise_seed: 195 },
        }
    }

    /// Head dim `D / heads`.
    pub fn head_dim(&self) -> usize {
        self.model_channels / self.num_heads
    }

    /// MLP hidden width `int(D·mlp_ratio)`.
    pub fn mlp_hidden(&self) -> usize {
        (self.model_channels as f64 * self.mlp_ratio) as usize
    }

    /// Features of one patch entering the patch embedding: `(C + 2)·p_t·p²`.
    pub fn patch_in_features(&self) -> usize {
        (self.in_channels + 2) * self.patch_temporal * self.patch_spatial * self.patch_spatial
    }

    /// Features of one patch leaving the final layer: `C_out·p_t·p²`.
    pub fn patch_out_features(&self) -> usize {
        self.out_channels * self.patch_temporal * self.patch_spatial * self.patch_spatial
    }

    /// The official split rule (`VideoRopePosition3DEmb`): `dim_h = dim_w = ⌊head_dim/6⌋·2`,
    /// `dim_t = head_dim − 2·dim_h` (128 → 44/42/42, 32 → 12/10/10), and
    /// `θ_a = 10000·ratio_a^(dim_a/(dim_a − 2))` (h/w ratio 3 at 42 channels: 31694.0193).
    pub fn rope_split(&self) -> RopeSplit {
        let head_dim = self.head_dim();
        let dim_h = head_dim / 6 * 2;
        let dim_t = head_dim - 2 * dim_h;
        let theta = |ratio: f64, dim: usize| 10000.0 * ratio.powf(dim as f64 / (dim as f64 - 2.0));
        RopeSplit {
            dim_t,
            dim_h,
            dim_w: dim_h,
            theta_t: theta(self.rope_t_extrapolation_ratio, dim_t),
            theta_h: theta(self.rope_h_extrapolation_ratio, dim_h),
            theta_w: theta(self.rope_w_extrapolation_ratio, dim_h),
        }
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = |field: &str, v: usize| if v > 0 { Ok(()) } else { Err(invalid(field, "must be > 0")) };
        positive("in_channels", self.in_channels)?;
        positive("out_channels", self.out_channels)?;
        positive("patch_spatial", self.patch_spatial)?;
        if self.patch_temporal != 1 {
            return Err(invalid(
                "patch_temporal",
                format!(
                    "{} is not supported: the per-frame timesteps need one latent frame per token frame",
                    self.patch_temporal
                ),
            ));
        }
        positive("model_channels", self.model_channels)?;
        positive("num_blocks", self.num_blocks)?;
        positive("num_heads", self.num_heads)?;
        if !self.model_channels.is_multiple_of(self.num_heads) {
            return Err(invalid(
                "num_heads",
                format!("{} heads do not divide model_channels {}", self.num_heads, self.model_channels),
            ));
        }
        let head_dim = self.head_dim();
        if !head_dim.is_multiple_of(2) || head_dim < 12 {
            return Err(invalid(
                "num_heads",
                format!(
                    "head dim {head_dim} must be even and ≥ 12 for the 3-D RoPE split (dim_h = ⌊head_dim/6⌋·2 > 2)"
                ),
            ));
        }
        if !(self.mlp_ratio.is_finite() && self.mlp_hidden() > 0) {
            return Err(invalid("mlp_ratio", format!("{} gives no MLP hidden width", self.mlp_ratio)));
        }
        positive("adaln_lora_dim", self.adaln_lora_dim)?;
        positive("crossattn_emb_channels", self.crossattn_emb_channels)?;
        positive("max_img_h", self.max_img_h)?;
        positive("max_img_w", self.max_img_w)?;
        positive("max_frames", self.max_frames)?;
        for (field, r) in [
            ("rope_t_extrapolation_ratio", self.rope_t_extrapolation_ratio),
            ("rope_h_extrapolation_ratio", self.rope_h_extrapolation_ratio),
            ("rope_w_extrapolation_ratio", self.rope_w_extrapolation_ratio),
        ] {
            if !(r.is_finite() && r > 0.0) {
                return Err(invalid(field, format!("{r} must be finite and > 0")));
            }
        }
        self.layout.validate(self)?;
        self.sampler.validate()
    }

    /// The `[model]` table of a model file (`models/cosmos.toml`), validated.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        #[derive(Deserialize)]
        struct ModelFile {
            model: Option<toml::Value>,
        }
        let file: ModelFile =
            toml::from_str(text).map_err(|e| ConfigError::File { path: "<toml>".into(), reason: e.to_string() })?;
        let model = file.model.ok_or_else(|| ConfigError::Missing { field: "model".into() })?;
        let cfg: Config = model.try_into().map_err(|e: toml::de::Error| invalid("model", e.message().to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads the `[model]` table of the model file at `path`.
    pub fn from_model_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::File { path: path.display().to_string(), reason: e.to_string() })?;
        Self::from_toml_str(&text).map_err(|e| match e {
            ConfigError::File { reason, .. } => ConfigError::File { path: path.display().to_string(), reason },
            other => other,
        })
    }

    /// A config from a golden `config.json` (the official constructor arguments plus `derived`,
    /// `denoiser`, `denoiser_test`, `readout` and `sampler`); every derived value it states is
    /// cross-checked against this crate's rules.
    ///
    /// Constructor arguments without effect on the computation are accepted and ignored:
    /// `atten_backend` (kernel choice), `sac_config` (activation checkpointing),
    /// `pos_emb_learnable` and `pos_emb_interpolation` (they only concern absolute position
    /// embeddings, which are off). Fixed architecture switches must have their one supported
    /// value; unknown arguments are rejected.
    pub fn from_golden_json(json: &Value) -> Result<Self, ConfigError> {
        let root = Json::root(json);
        let kw = root.field("constructor_kwargs")?;
        for (key, arg) in kw.entries()? {
            let fixed = match key {
                "concat_padding_mask" | "use_adaln_lora" => Some(Value::Bool(true)),
                "extra_per_block_abs_pos_emb" | "rope_enable_fps_modulation" => Some(Value::Bool(false)),
                "pos_emb_cls" => Some(Value::from("rope3d")),
                "timestep_scale" => Some(Value::from(1.0)),
                "atten_backend" | "sac_config" | "pos_emb_learnable" | "pos_emb_interpolation" => None,
                "max_img_h"
                | "max_img_w"
                | "max_frames"
                | "in_channels"
                | "out_channels"
                | "patch_spatial"
                | "patch_temporal"
                | "model_channels"
                | "num_blocks"
                | "num_heads"
                | "mlp_ratio"
                | "crossattn_emb_channels"
                | "adaln_lora_dim"
                | "rope_h_extrapolation_ratio"
                | "rope_w_extrapolation_ratio"
                | "rope_t_extrapolation_ratio" => None,
                _ => return Err(invalid(arg.path(), "unknown constructor argument")),
            };
            if let Some(want) = fixed {
                expect(&arg, &want)?;
            }
        }
        let usize_arg = |key: &str| kw.field(key)?.usize();
        let f64_arg = |key: &str| kw.field(key)?.f64();
        let (c, t, h, w) = match root.nested("derived.latent_shape_CTHW")?.usize_list()?.as_slice() {
            &[c, t, h, w] => (c, t, h, w),
            other => return Err(invalid("derived.latent_shape_CTHW", format!("{other:?} is not [C, T, H, W]"))),
        };
        let (chunk, dim) = match root.nested("readout.action_chunk_shape")?.usize_list()?.as_slice() {
            &[chunk, dim] => (chunk, dim),
            other => return Err(invalid("readout.action_chunk_shape", format!("{other:?} is not [chunk, dim]"))),
        };
        let readout_frame = root.nested("readout.frame")?.usize()?;
        let layout = Layout {
            latent_frames: t,
            latent_height: h,
            latent_width: w,
            conditioning_frames: root.nested("denoiser_test.num_conditional_frames")?.usize()?,
            proprio_frame: optional(&root, "denoiser_test.proprio_frame", Json::usize)?,
            wrist_frame: None,
            primary_frame: None,
            action_frame: readout_frame,
            future_proprio_frame: None,
            future_wrist_frame: None,
            future_primary_frame: None,
            value_frame: Some(readout_frame),
            action_chunk: chunk,
            action_dim: dim,
            proprio_dim: Layout::libero().proprio_dim,
        };
        let sampler = root.field("sampler")?;
        let cfg = Self {
            in_channels: usize_arg("in_channels")?,
            out_channels: usize_arg("out_channels")?,
            patch_spatial: usize_arg("patch_spatial")?,
            patch_temporal: usize_arg("patch_temporal")?,
            model_channels: usize_arg("model_channels")?,
            num_blocks: usize_arg("num_blocks")?,
            num_heads: usize_arg("num_heads")?,
            mlp_ratio: f64_arg("mlp_ratio")?,
            adaln_lora_dim: usize_arg("adaln_lora_dim")?,
            crossattn_emb_channels: usize_arg("crossattn_emb_channels")?,
            max_img_h: usize_arg("max_img_h")?,
            max_img_w: usize_arg("max_img_w")?,
            max_frames: usize_arg("max_frames")?,
            rope_t_extrapolation_ratio: f64_arg("rope_t_extrapolation_ratio")?,
            rope_h_extrapolation_ratio: f64_arg("rope_h_extrapolation_ratio")?,
            rope_w_extrapolation_ratio: f64_arg("rope_w_extrapolation_ratio")?,
            rope_buffers: RopeBuffers::F32,
            layout,
            sampler: SamplerConfig {
                sigma_max: sampler.field("sigma_max")?.f64()?,
                sigma_min: sampler.field("sigma_min")?.f64()?,
                rho: sampler.field("rho")?.f64()?,
                num_stages: sampler.field("num_steps")?.usize()?,
                noise_seed: sampler.field("noise_seed")?.u32()?,
            },
        };
        if c != cfg.in_channels {
            return Err(invalid("derived.latent_shape_CTHW", format!("C = {c} but in_channels = {}", cfg.in_channels)));
        }
        cfg.validate()?;
        cfg.check_golden_settings(&root)?;
        cfg.check_derived(&root)?;
        Ok(cfg)
    }

    /// The denoiser and sampler settings this crate implements (spec §4, §5).
    fn check_golden_settings(&self, root: &Json) -> Result<(), ConfigError> {
        for (path, want) in [
            ("denoiser.scaling", Value::from("rectified_flow")),
            ("denoiser.sigma_data", Value::from(1.0)),
            ("denoiser.rectified_flow_t_scaling_factor", Value::from(1.0)),
            ("denoiser.sigma_conditional", Value::from(0.0)),
            ("denoiser.denoise_replace_gt_frames", Value::Bool(true)),
            ("sampler.solver_option", Value::from("2ab")),
        ] {
            expect(&root.nested(path)?, &want)?;
        }
        if let Some(calls) = optional(root, "sampler.dit_calls", Json::usize)? {
            if calls != self.sampler.num_stages {
                return Err(invalid("sampler.dit_calls", format!("{calls} ≠ num_steps {}", self.sampler.num_stages)));
            }
        }
        if let Some(sigmas) =
            optional(root, "sampler.sigmas", |j| j.items()?.iter().map(Json::f64).collect::<Result<Vec<_>, _>>())?
        {
            let schedule = self.sampler.karras().schedule().map_err(|e| invalid("sampler", e.to_string()))?;
            let ours = &schedule.sigmas()[..self.sampler.num_stages];
            if sigmas.len() != ours.len() || sigmas.iter().zip(ours).any(|(a, b)| !close(*a, *b)) {
                return Err(invalid("sampler.sigmas", format!("{sigmas:?} ≠ the Karras schedule {ours:?}")));
            }
        }
        Ok(())
    }

    /// Cross-checks the `derived` values a golden config states (those present).
    fn check_derived(&self, root: &Json) -> Result<(), ConfigError> {
        let rope = self.rope_split();
        let (gt, gh, gw) = self.layout.grid(self);
        let counts = [
            ("derived.head_dim", self.head_dim()),
            ("derived.mlp_hidden", self.mlp_hidden()),
            ("derived.patch_embed_in_features", self.patch_in_features()),
            ("derived.final_layer_out_features", self.patch_out_features()),
            ("derived.num_tokens", gt * gh * gw),
            ("derived.timestep_sinusoid_half", self.model_channels / 2),
            ("derived.rope.dim_t", rope.dim_t),
            ("derived.rope.dim_h", rope.dim_h),
            ("derived.rope.dim_w", rope.dim_w),
            ("derived.rope.n_freq_t", rope.dim_t / 2),
            ("derived.rope.n_freq_h", rope.dim_h / 2),
            ("derived.rope.n_freq_w", rope.dim_w / 2),
        ];
        for (field, ours) in counts {
            if let Some(stated) = optional(root, field, Json::usize)? {
                if stated != ours {
                    return Err(invalid(field, format!("{stated} ≠ {ours} derived from the constructor arguments")));
                }
            }
        }
        if let Some(grid) = optional(root, "derived.patch_grid_THW", Json::usize_list)? {
            if grid != [gt, gh, gw] {
                return Err(invalid("derived.patch_grid_THW", format!("{grid:?} ≠ [{gt}, {gh}, {gw}]")));
            }
        }
        for (field, ours) in [
            ("derived.rope.theta_t", rope.theta_t),
            ("derived.rope.theta_h", rope.theta_h),
            ("derived.rope.theta_w", rope.theta_w),
        ] {
            if let Some(stated) = optional(root, field, Json::f64)? {
                if !close(stated, ours) {
                    return Err(invalid(field, format!("{stated} ≠ {ours} from 10000·ratio^(dim/(dim−2))")));
                }
            }
        }
        if optional(root, "derived.rope.fps_modulation", Json::bool)? == Some(true) {
            return Err(invalid("derived.rope.fps_modulation", "fps modulation is not supported"));
        }
        Ok(())
    }
}

/// Equal to 1e-12 relative (CONVENTIONS.md: σ schedules and derived constants).
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * a.abs().max(b.abs())
}

fn same_json(a: &Value, b: &Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// The value at the dotted `path` read by `read`, if the path is present.
fn optional<'a, T>(
    root: &Json<'a>,
    path: &str,
    read: impl Fn(&Json<'a>) -> Result<T, JsonError>,
) -> Result<Option<T>, ConfigError> {
    Ok(root.nested(path).ok().map(|j| read(&j)).transpose()?)
}

/// `j` must be `want`, the one supported value.
fn expect(j: &Json, want: &Value) -> Result<(), ConfigError> {
    if same_json(j.value(), want) {
        Ok(())
    } else {
        Err(invalid(j.path(), format!("{} is not supported (only {want})", j.value())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_heads(model_channels: usize, num_heads: usize) -> Config {
        Config { model_channels, num_heads, ..Config::libero_2b() }
    }

    #[test]
    fn rope_split_rule_matches_both_known_head_dims() {
        // spec §1: head dim 128 → t 44, h 42, w 42; golden config.json: head dim 32 → 12/10/10.
        let full = Config::libero_2b().rope_split();
        assert_eq!((full.dim_t, full.dim_h, full.dim_w), (44, 42, 42));
        assert_eq!(full.theta_t, 10000.0);
        assert!((full.theta_h - 31694.0193).abs() < 1e-4, "{}", full.theta_h);
        assert_eq!(full.theta_h, full.theta_w);
        let small = with_heads(128, 4).rope_split();
        assert_eq!((small.dim_t, small.dim_h, small.dim_w), (12, 10, 10));
        assert!((small.theta_h - 39482.22038857477).abs() < 1e-8);
        // head dim 40: ⌊40/6⌋·2 = 12, t = 16
        let other = with_heads(120, 3).rope_split();
        assert_eq!((other.dim_t, other.dim_h, other.dim_w), (16, 12, 12));
    }

    #[test]
    fn derived_sizes() {
        let cfg = Config::libero_2b();
        assert_eq!(
            (cfg.head_dim(), cfg.mlp_hidden(), cfg.patch_in_features(), cfg.patch_out_features()),
            (128, 8192, 72, 64)
        );
        cfg.validate().unwrap();
    }

    #[test]
    fn validation_names_the_field() {
        let field_of = |cfg: Config| match cfg.validate().unwrap_err() {
            ConfigError::Invalid { field, .. } | ConfigError::Missing { field } => field,
            ConfigError::Json(JsonError { path, .. }) | ConfigError::File { path, .. } => path,
        };
        assert_eq!(field_of(with_heads(2048, 3)), "num_heads");
        assert_eq!(field_of(with_heads(2048, 256)), "num_heads"); // head dim 8 < 12
        assert_eq!(field_of(Config { patch_temporal: 2, ..Config::libero_2b() }), "patch_temporal");
        assert_eq!(
            field_of(Config { rope_h_extrapolation_ratio: 0.0, ..Config::libero_2b() }),
            "rope_h_extrapolation_ratio"
        );
        let mut cfg = Config::libero_2b();
        cfg.sampler.sigma_min = 100.0;
        assert_eq!(field_of(cfg), "sampler");
    }
}
