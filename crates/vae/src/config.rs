//! The VAE config (spec §1): the `WanVAE_` constructor arguments of `vae2_1.py` / `vae2_2.py`
//! plus the per-channel latent normalisation tables (§3.3).
//!
//! [`Config::wan21`] and [`Config::wan22`] are the released models; [`Config::from_golden_json`]
//! builds any small config of either architecture from a golden `config.json`. Every
//! constructor validates, and an error names the offending field (official spelling).

use serde_json::Value;
use wamachine_core::json::{Json, JsonError};

/// An invalid or incomplete config; `field` is the dotted path of the bad value in the
/// golden `config.json` (official names, e.g. `constructor.temperal_downsample`).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConfigError {
    #[error("config field `{field}`: {reason}")]
    Invalid { field: String, reason: String },
    /// A golden `config.json` lacks a field or holds one of the wrong type.
    #[error("config.json: {0}")]
    Json(#[from] JsonError),
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid { field: field.to_string(), reason: reason.into() }
}

/// Which official module tree: `wan/modules/vae2_1.py` or `wan/modules/vae2_2.py`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    /// Wan2.1 VAE (Cosmos Policy): flat `downsamples` / `upsamples` sequences, RGB in and out.
    Wan21,
    /// Wan2.2 VAE (Fast-WAM, Motus): 2×2 patchify, residual levels with parameter-free
    /// AvgDown3D / DupUp3D shortcuts, separate decoder width `dec_dim`.
    Wan22,
}

/// Wan2.1 latent mean / std (spec §3.3), 16 channels.
const WAN21_MEAN: [f32; 16] = [
    -0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508, 0.4134, -0.0715, 0.5517, -0.3632, -0.1922,
    -0.9497, 0.2503, -0.2921,
];
const WAN21_STD: [f32; 16] = [
    2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743, 3.2687, 2.1526, 2.8652, 1.5579, 1.6382, 1.1253,
    2.8251, 1.9160,
];

/// Wan2.2 latent mean / std (spec §3.3), 48 channels.
const WAN22_MEAN: [f32; 48] = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813, 0.0891, 0.1570,
    -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502, -0.2055, -0.0322,
    0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313, -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520,
    0.3748, 0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667,
];
const WAN22_STD: [f32; 48] = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901, 0.6885, 0.6165,
    0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659, 0.7069, 0.5338, 0.4889, 0.4917,
    0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944, 0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600,
    0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
];

/// Encoder frames are consumed as 1, 4, 4, … by the official `encode` (spec §4).
pub const ENCODE_CHUNK: usize = 4;

/// The architecture and latent normalisation of one Wan VAE.
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    pub version: Version,
    /// Encoder base width (`dim`).
    pub dim: usize,
    /// Decoder base width: `dec_dim` in Wan2.2; Wan2.1's decoder uses `dim`.
    pub dec_dim: usize,
    /// Latent channels (`z_dim`); the encoder head emits `2·z_dim` moments.
    pub z_dim: usize,
    pub dim_mult: Vec<usize>,
    pub num_res_blocks: usize,
    /// `temperal_downsample` (official spelling in the files): one flag per down level; the
    /// decoder's `temperal_upsample` is its reverse.
    pub temporal_downsample: Vec<bool>,
    /// Per-channel latent mean `mean_c` (spec §3.3).
    pub latent_mean: Vec<f32>,
    /// Per-channel latent std `std_c` (spec §3.3).
    pub latent_std: Vec<f32>,
}

impl Config {
    /// The released Wan2.1 VAE (`Wan2.1_VAE.pth`, Cosmos Policy's tokenizer), spec §1.
    pub fn wan21() -> Self {
        Self {
            version: Version::Wan21,
            dim: 96,
            dec_dim: 96,
            z_dim: 16,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            temporal_downsample: vec![false, true, true],
            latent_mean: WAN21_MEAN.to_vec(),
            latent_std: WAN21_STD.to_vec(),
        }
    }

    /// The released Wan2.2 VAE (`Wan2.2_VAE.pth`, Fast-WAM and Motus), spec §1.
    pub fn wan22() -> Self {
        Self {
            version: Version::Wan22,
            dim: 160,
            dec_dim: 256,
            z_dim: 48,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            temporal_downsample: vec![false, true, true],
            latent_mean: WAN22_MEAN.to_vec(),
            latent_std: WAN22_STD.to_vec(),
        }
    }

    /// A config from a golden `config.json`: the module tree from `vae` (names `vae2_1.py` or
    /// `vae2_2.py`), the architecture from `constructor`, the tables from `latent_mean` /
    /// `latent_std`. Unknown constructor arguments are rejected; `dropout` is accepted and
    /// unused (inference), `attn_scales` must be empty for Wan2.1 (the released and golden
    /// value) and is unused by `vae2_2.py`.
    pub fn from_golden_json(json: &Value) -> Result<Self, ConfigError> {
        let root = Json::root(json);
        let vae = root.field("vae")?.str()?;
        let version = match (vae.contains("vae2_1"), vae.contains("vae2_2")) {
            (true, false) => Version::Wan21,
            (false, true) => Version::Wan22,
            _ => return Err(invalid("vae", format!("`{vae}` names neither vae2_1.py nor vae2_2.py (exactly one)"))),
        };
        let ctor = root.field("constructor")?;
        let known: &[&str] = match version {
            Version::Wan21 => {
                &["dim", "z_dim", "dim_mult", "num_res_blocks", "attn_scales", "temperal_downsample", "dropout"]
            }
            Version::Wan22 => &[
                "dim",
                "dec_dim",
                "z_dim",
                "dim_mult",
                "num_res_blocks",
                "attn_scales",
                "temperal_downsample",
                "dropout",
            ],
        };
        if let Some((_, arg)) = ctor.entries()?.into_iter().find(|(k, _)| !known.contains(k)) {
            return Err(invalid(arg.path(), format!("not an argument of {vae}")));
        }
        let dim = ctor.field("dim")?.usize()?;
        let dec_dim = match version {
            Version::Wan21 => dim,
            Version::Wan22 => ctor.field("dec_dim")?.usize()?,
        };
        let attn_scales = match ctor.optional("attn_scales") {
            None => Vec::new(),
            Some(j) => j.items()?.iter().map(Json::f64).collect::<Result<Vec<_>, _>>()?,
        };
        if version == Version::Wan21 && !attn_scales.is_empty() {
            return Err(invalid(
                "constructor.attn_scales",
                format!("{attn_scales:?}: level attention blocks are not implemented (released and golden value: [])"),
            ));
        }
        if let Some(j) = ctor.optional("dropout") {
            let p = j.f64()?;
            if !(0.0..1.0).contains(&p) {
                return Err(invalid("constructor.dropout", format!("{p} is not a probability in [0, 1)")));
            }
        }
        let z_dim = ctor.field("z_dim")?.usize()?;
        let dim_mult = ctor.field("dim_mult")?.usize_list()?;
        let temporal_downsample =
            ctor.field("temperal_downsample")?.items()?.iter().map(Json::bool).collect::<Result<Vec<_>, _>>()?;
        let table = |name: &str| -> Result<Vec<f32>, JsonError> {
            root.field(name)?.items()?.iter().map(|x| x.f64().map(|f| f as f32)).collect()
        };
        let cfg = Self {
            version,
            dim,
            dec_dim,
            z_dim,
            dim_mult,
            num_res_blocks: ctor.field("num_res_blocks")?.usize()?,
            temporal_downsample,
            latent_mean: table("latent_mean")?,
            latent_std: table("latent_std")?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks that the official code builds and runs this config (field names as in the
    /// golden `config.json`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (field, v) in [
            ("constructor.dim", self.dim),
            ("constructor.dec_dim", self.dec_dim),
            ("constructor.z_dim", self.z_dim),
            ("constructor.num_res_blocks", self.num_res_blocks),
        ] {
            if v == 0 {
                return Err(invalid(field, "must be at least 1"));
            }
        }
        if self.dim_mult.is_empty() || self.dim_mult.contains(&0) {
            return Err(invalid(
                "constructor.dim_mult",
                format!("{:?}: needs at least one level, all ≥ 1", self.dim_mult),
            ));
        }
        if self.temporal_downsample.len() + 1 != self.dim_mult.len() {
            return Err(invalid(
                "constructor.temperal_downsample",
                format!(
                    "{} flags for {} levels (one per down level, {} expected)",
                    self.temporal_downsample.len(),
                    self.dim_mult.len(),
                    self.dim_mult.len() - 1
                ),
            ));
        }
        // The official encode feeds chunks of 4 frames: a third temporal ×2 would see a chunk
        // of one frame and fail (spec §4).
        if self.temporal_stride() > ENCODE_CHUNK {
            return Err(invalid(
                "constructor.temperal_downsample",
                format!("{:?}: at most 2 temporal downsamples (encode chunks of 4 frames)", self.temporal_downsample),
            ));
        }
        for (field, table) in [("latent_mean", &self.latent_mean), ("latent_std", &self.latent_std)] {
            if table.len() != self.z_dim {
                return Err(invalid(field, format!("{} entries, z_dim is {}", table.len(), self.z_dim)));
            }
            if table.iter().any(|x| !x.is_finite()) {
                return Err(invalid(field, "has a non-finite entry"));
            }
        }
        if self.latent_std.contains(&0.0) {
            return Err(invalid("latent_std", "has a zero entry"));
        }
        // vae2_1.py halves the input width of decoder levels 1–3 only (`in_dim // 2`)
        if self.version == Version::Wan21 && self.dim_mult.len() > 4 {
            return Err(invalid("constructor.dim_mult", format!("{:?}: Wan2.1 has at most 4 levels", self.dim_mult)));
        }
        if self.version == Version::Wan22 {
            self.validate_wan22_shortcuts()?;
        }
        Ok(())
    }

    /// AvgDown3D / DupUp3D regroup channels: `in·F` must divide by `out` (down) and `out·F`
    /// by `in` (up), with `F = ft·fs²` (spec §2).
    fn validate_wan22_shortcuts(&self) -> Result<(), ConfigError> {
        let enc = self.encoder_dims();
        for i in 0..self.dim_mult.len() {
            let (cin, cout) = (enc[i], enc[i + 1]);
            let f = self.down_factor_t(i) * self.down_factor_s(i).pow(2);
            if !(cin * f).is_multiple_of(cout) {
                return Err(invalid(
                    "constructor.dim_mult",
                    format!("encoder level {i}: AvgDown3D {cin}→{cout} with factor {f} does not regroup evenly"),
                ));
            }
        }
        let dec = self.decoder_dims();
        for i in 0..self.dim_mult.len() - 1 {
            let (cin, cout) = (dec[i], dec[i + 1]);
            let f = self.up_factor_t(i) * 4;
            if !(cout * f).is_multiple_of(cin) {
                return Err(invalid(
                    "constructor.dim_mult",
                    format!("decoder level {i}: DupUp3D {cin}→{cout} with factor {f} does not regroup evenly"),
                ));
            }
        }
        Ok(())
    }

    /// Encoder widths `[dim·1] + [dim·m for m in dim_mult]` (conv1 output, then each level).
    pub fn encoder_dims(&self) -> Vec<usize> {
        std::iter::once(self.dim).chain(self.dim_mult.iter().map(|m| self.dim * m)).collect()
    }

    /// Decoder widths `[d·mult[-1]] + [d·m for m in reversed(dim_mult)]`, d = `dec_dim`.
    pub fn decoder_dims(&self) -> Vec<usize> {
        let last = *self.dim_mult.last().unwrap_or(&1);
        std::iter::once(self.dec_dim * last).chain(self.dim_mult.iter().rev().map(|m| self.dec_dim * m)).collect()
    }

    /// Temporal factor of encoder level `i` (2 where it downsamples in time).
    pub(crate) fn down_factor_t(&self, i: usize) -> usize {
        if self.temporal_downsample.get(i).copied().unwrap_or(false) {
            2
        } else {
            1
        }
    }

    /// Spatial factor of encoder level `i` (2 on every level but the last).
    pub(crate) fn down_factor_s(&self, i: usize) -> usize {
        if i + 1 < self.dim_mult.len() {
            2
        } else {
            1
        }
    }

    /// Temporal factor of decoder level `i` (`temperal_upsample = reversed(temperal_downsample)`).
    pub(crate) fn up_factor_t(&self, i: usize) -> usize {
        let n = self.temporal_downsample.len();
        if i < n && self.temporal_downsample[n - 1 - i] {
            2
        } else {
            1
        }
    }

    /// Pixel-space patch size: 2 for Wan2.2 (spec §2 patchify), 1 for Wan2.1.
    pub fn patch_size(&self) -> usize {
        match self.version {
            Version::Wan21 => 1,
            Version::Wan22 => 2,
        }
    }

    /// Pixels per latent row / column (Wan2.1 released: 8, Wan2.2: 16).
    pub fn spatial_stride(&self) -> usize {
        self.patch_size() << (self.dim_mult.len() - 1)
    }

    /// Pixel frames per latent frame after the first (released: 4; T = 1 + s·k → 1 + k).
    pub fn temporal_stride(&self) -> usize {
        1 << self.temporal_downsample.iter().filter(|&&t| t).count()
    }

    /// Latent shape `[z, 1 + (T−1)/s_t, H/s, W/s]` of a `[3, T, H, W]` video.
    pub fn latent_shape(&self, frames: usize, height: usize, width: usize) -> [usize; 4] {
        let s = self.spatial_stride();
        [self.z_dim, 1 + (frames - 1) / self.temporal_stride(), height / s, width / s]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_configs_validate_and_have_the_spec_strides() {
        for (cfg, s, dec) in [
            (Config::wan21(), 8, vec![384, 384, 384, 192, 96]),
            (Config::wan22(), 16, vec![1024, 1024, 1024, 512, 256]),
        ] {
            cfg.validate().unwrap();
            assert_eq!(cfg.spatial_stride(), s);
            assert_eq!(cfg.temporal_stride(), 4);
            assert_eq!(cfg.decoder_dims(), dec);
        }
        assert_eq!(Config::wan21().latent_shape(33, 224, 224), [16, 9, 28, 28]);
        assert_eq!(Config::wan22().latent_shape(1, 224, 448), [48, 1, 14, 28]);
        assert_eq!(Config::wan22().encoder_dims(), vec![160, 160, 320, 640, 640]);
    }

    #[test]
    fn errors_name_the_field() {
        let base = serde_json::json!({
            "vae": "Wan2.2 VAE (wan/modules/vae2_2.py WanVAE_)",
            "constructor": {"dim": 8, "dec_dim": 4, "z_dim": 2, "dim_mult": [1, 2, 2], "num_res_blocks": 1,
                            "attn_scales": [], "temperal_downsample": [true, false], "dropout": 0.0},
            "latent_mean": [0.0, 0.1], "latent_std": [1.0, 2.0]
        });
        let cfg = Config::from_golden_json(&base).unwrap();
        assert_eq!(
            (cfg.version, cfg.dim, cfg.dec_dim, cfg.temporal_stride(), cfg.spatial_stride()),
            (Version::Wan22, 8, 4, 2, 8)
        );
        let field_of = |edit: &dyn Fn(&mut Value)| {
            let mut j = base.clone();
            edit(&mut j);
            match Config::from_golden_json(&j).unwrap_err() {
                ConfigError::Invalid { field, .. } | ConfigError::Json(JsonError { path: field, .. }) => field,
            }
        };
        assert_eq!(field_of(&|j| j["vae"] = "vae3".into()), "vae");
        assert_eq!(
            field_of(&|j| j["constructor"]["temperal_downsample"] = serde_json::json!([true, true, true])),
            "constructor.temperal_downsample"
        );
        assert_eq!(field_of(&|j| j["latent_std"] = serde_json::json!([1.0])), "latent_std");
        assert_eq!(field_of(&|j| j["latent_std"] = serde_json::json!([1.0, 0.0])), "latent_std");
        assert_eq!(field_of(&|j| j["constructor"]["extra"] = 1.into()), "constructor.extra");
        assert_eq!(field_of(&|j| j["constructor"]["dim"] = (-1).into()), "constructor.dim");
        assert_eq!(
            field_of(&|j| {
                j["constructor"].as_object_mut().unwrap().remove("dec_dim");
            }),
            "constructor.dec_dim"
        );
        // AvgDown3D 8→24 (factor 4) does not regroup, nor does the last level's 16→32 (factor 1)
        assert_eq!(field_of(&|j| j["constructor"]["dim_mult"] = serde_json::json!([1, 3, 3])), "constructor.dim_mult");
        assert_eq!(field_of(&|j| j["constructor"]["dim_mult"] = serde_json::json!([1, 2, 4])), "constructor.dim_mult");
        let mut v21 = base.clone();
        v21["vae"] = "wan/modules/vae2_1.py".into();
        v21["constructor"].as_object_mut().unwrap().remove("dec_dim");
        assert_eq!(Config::from_golden_json(&v21).unwrap().dec_dim, 8);
        v21["constructor"]["attn_scales"] = serde_json::json!([0.5]);
        assert!(
            matches!(Config::from_golden_json(&v21), Err(ConfigError::Invalid { field, .. }) if field == "constructor.attn_scales")
        );
    }
}
