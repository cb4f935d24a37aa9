//! The LIBERO latent layout (spec §6): which latent frame holds what, the condition mask,
//! latent injection by tiling, readout by averaging, and min/max (un)normalisation.

use candle_core::{DType, Device, Result, Tensor, D};
use serde::{Deserialize, Serialize};

use crate::config::{invalid, Config, ConfigError};

/// Roles of the latent frames of one sample. Frames `0..conditioning_frames` are conditioning
/// frames (clean latents, mask 1); the others are generated. Roles a layout does not have are
/// `None` (the golden model's 3-frame layout has no camera frames).
///
/// LIBERO ([`Layout::libero`]): 0 blank, 1 proprio, 2 wrist, 3 primary | 4 action chunk,
/// 5 future proprio, 6 future wrist, 7 future primary, 8 value.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    /// Latent frames T, height H and width W of one sample.
    pub latent_frames: usize,
    pub latent_height: usize,
    pub latent_width: usize,
    /// Number of leading conditioning frames.
    pub conditioning_frames: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio_frame: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wrist_frame: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub primary_frame: Option<usize>,
    /// The generated frame holding the action chunk.
    pub action_frame: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub future_proprio_frame: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub future_wrist_frame: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub future_primary_frame: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value_frame: Option<usize>,
    /// Action chunk `[action_chunk, action_dim]` (LIBERO: 16 × 7, time-major).
    pub action_chunk: usize,
    pub action_dim: usize,
    /// Proprio vector length (LIBERO: gripper 2 + position 3 + quaternion 4 = 9).
    pub proprio_dim: usize,
}

impl Layout {
    /// The LIBERO layout: 9 latent frames of 28 × 28, 4 conditioning frames (spec §6).
    pub fn libero() -> Self {
        Self {
            latent_frames: 9,
            latent_height: 28,
            latent_width: 28,
            conditioning_frames: 4,
            proprio_frame: Some(1),
            wrist_frame: Some(2),
            primary_frame: Some(3),
            action_frame: 4,
            future_proprio_frame: Some(5),
            future_wrist_frame: Some(6),
            future_primary_frame: Some(7),
            value_frame: Some(8),
            action_chunk: 16,
            action_dim: 7,
            proprio_dim: 9,
        }
    }

    /// Patch grid `(T, H/p, W/p)` of the layout's latent.
    pub fn grid(&self, cfg: &Config) -> (usize, usize, usize) {
        (self.latent_frames, self.latent_height / cfg.patch_spatial, self.latent_width / cfg.patch_spatial)
    }

    /// `[B, C, T, H, W]` of a batch of latents.
    pub fn latent_shape(&self, cfg: &Config, batch: usize) -> (usize, usize, usize, usize, usize) {
        (batch, cfg.in_channels, self.latent_frames, self.latent_height, self.latent_width)
    }

    pub(crate) fn validate(&self, cfg: &Config) -> std::result::Result<(), ConfigError> {
        let p = cfg.patch_spatial;
        if self.latent_frames == 0 || self.latent_frames > cfg.max_frames {
            return Err(invalid(
                "layout.latent_frames",
                format!("{} must be in 1..={} (max_frames)", self.latent_frames, cfg.max_frames),
            ));
        }
        for (field, size, max) in [
            ("layout.latent_height", self.latent_height, cfg.max_img_h),
            ("layout.latent_width", self.latent_width, cfg.max_img_w),
        ] {
            if size == 0 || size % p != 0 || size / p > max / p {
                return Err(invalid(
                    field,
                    format!("{size} must be a positive multiple of patch_spatial {p} with {size}/{p} ≤ {max}/{p}"),
                ));
            }
        }
        if self.conditioning_frames >= self.latent_frames {
            return Err(invalid(
                "layout.conditioning_frames",
                format!("{} leaves no generated frame of {}", self.conditioning_frames, self.latent_frames),
            ));
        }
        let conditioning = [
            ("layout.proprio_frame", self.proprio_frame),
            ("layout.wrist_frame", self.wrist_frame),
            ("layout.primary_frame", self.primary_frame),
        ];
        for (field, frame) in conditioning {
            if let Some(f) = frame.filter(|&f| f >= self.conditioning_frames) {
                return Err(invalid(
                    field,
                    format!("frame {f} is not a conditioning frame (0..{})", self.conditioning_frames),
                ));
            }
        }
        let generated = [
            ("layout.action_frame", Some(self.action_frame)),
            ("layout.future_proprio_frame", self.future_proprio_frame),
            ("layout.future_wrist_frame", self.future_wrist_frame),
            ("layout.future_primary_frame", self.future_primary_frame),
            ("layout.value_frame", self.value_frame),
        ];
        for (field, frame) in generated {
            if let Some(f) = frame.filter(|&f| f < self.conditioning_frames || f >= self.latent_frames) {
                return Err(invalid(
                    field,
                    format!(
                        "frame {f} is not a generated frame ({}..{})",
                        self.conditioning_frames, self.latent_frames
                    ),
                ));
            }
        }
        let volume = cfg.in_channels * self.latent_height * self.latent_width;
        let actions = self.action_chunk * self.action_dim;
        if actions == 0 || actions > volume {
            return Err(invalid(
                "layout.action_chunk",
                format!("{} × {} actions do not fit a frame of {volume} values", self.action_chunk, self.action_dim),
            ));
        }
        if self.proprio_dim == 0 || self.proprio_dim > volume {
            return Err(invalid(
                "layout.proprio_dim",
                format!("{} does not fit a frame of {volume} values", self.proprio_dim),
            ));
        }
        Ok(())
    }

    /// Condition mask `[B, 1, T, H, W]` (f32): 1 on the conditioning frames, 0 elsewhere.
    pub fn condition_mask(&self, batch: usize, device: &Device) -> Result<Tensor> {
        let per_frame: Vec<f32> =
            (0..self.latent_frames).map(|t| if t < self.conditioning_frames { 1.0 } else { 0.0 }).collect();
        Tensor::from_vec(per_frame, (1, 1, self.latent_frames, 1, 1), device)?
            .broadcast_as((batch, 1, self.latent_frames, self.latent_height, self.latent_width))?
            .contiguous()
    }

    /// `latents` `[B, C, T, H, W]` with latent frame `frame` replaced by `values` `[B, …]`
    /// tiled over it (spec §6 latent injection): the frame flattened in (C, H, W) order gets
    /// `flat[i] = v[i mod n]`, `v` = `values` flattened per sample (an action chunk time-major).
    pub fn inject(&self, latents: &Tensor, frame: usize, values: &Tensor) -> Result<Tensor> {
        let (b, c, t, h, w) = latents.dims5()?;
        if frame >= t {
            candle_core::bail!("inject: frame {frame} outside the {t} latent frames");
        }
        let tiled = tile(&values.flatten_from(1)?, (c, h, w))?.to_dtype(latents.dtype())?.unsqueeze(2)?;
        let mut parts = Vec::with_capacity(3);
        if frame > 0 {
            parts.push(latents.narrow(2, 0, frame)?);
        }
        parts.push(tiled);
        if frame + 1 < t {
            parts.push(latents.narrow(2, frame + 1, t - frame - 1)?);
        }
        Tensor::cat(&parts, 2).and_then(|x| x.reshape((b, c, t, h, w)))
    }

    /// The action chunk `[B, chunk, dim]` of a sample (spec §6 readout): the action frame
    /// flattened, its first `⌊V/n⌋·n` values (n = chunk·dim) split into repeats of n and averaged.
    pub fn read_actions(&self, sample: &Tensor) -> Result<Tensor> {
        let b = sample.dim(0)?;
        read_tiled(sample, self.action_frame, self.action_chunk * self.action_dim)?.reshape((
            b,
            self.action_chunk,
            self.action_dim,
        ))
    }

    /// The predicted future proprio `[B, proprio_dim]` (same averaging as the actions), if the
    /// layout has a future-proprio frame.
    pub fn read_future_proprio(&self, sample: &Tensor) -> Result<Option<Tensor>> {
        self.future_proprio_frame.map(|f| read_tiled(sample, f, self.proprio_dim)).transpose()
    }

    /// Raw value `[B]`: the mean of the whole value frame, before [`value_from_raw`].
    pub fn read_value_raw(&self, sample: &Tensor) -> Result<Option<Tensor>> {
        self.value_frame.map(|f| sample.narrow(2, f, 1)?.flatten_from(1)?.to_dtype(DType::F32)?.mean(1)).transpose()
    }
}

/// `[B, n]` → `[B, C, H, W]` with `flat[i] = v[i mod n]` over the (C, H, W)-flattened frame.
pub fn tile(values: &Tensor, (c, h, w): (usize, usize, usize)) -> Result<Tensor> {
    let (b, n) = values.dims2()?;
    let volume = c * h * w;
    let reps = volume.div_ceil(n);
    values.repeat((1, reps))?.narrow(1, 0, volume)?.reshape((b, c, h, w))
}

/// Mean over the full repeats of an n-vector tiled into frame `frame` of `[B, C, T, H, W]`.
fn read_tiled(sample: &Tensor, frame: usize, n: usize) -> Result<Tensor> {
    let flat = sample.narrow(2, frame, 1)?.flatten_from(1)?.to_dtype(DType::F32)?;
    let (b, volume) = flat.dims2()?;
    let k = volume / n;
    if k == 0 {
        candle_core::bail!("readout: a frame of {volume} values holds no full repeat of {n}");
    }
    flat.narrow(1, 0, k * n)?.reshape((b, k, n))?.mean(1)
}

/// Value in [0, 1] from the raw frame mean: `clamp((v + 1)/2, 0, 1)`.
pub fn value_from_raw(raw: &Tensor) -> Result<Tensor> {
    ((raw + 1.0)? * 0.5)?.clamp(0f32, 1f32)
}

/// Per-dimension min/max statistics of the dataset (`libero_dataset_statistics.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MinMax {
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl MinMax {
    /// `{name}_min` / `{name}_max` of a statistics JSON (`name` = `actions` or `proprio`).
    pub fn from_statistics(json: &serde_json::Value, name: &str) -> Result<Self> {
        let read = |key: String| -> Result<Vec<f32>> {
            let arr = json
                .get(&key)
                .and_then(|v| v.as_array())
                .ok_or_else(|| candle_core::Error::Msg(format!("statistics have no array `{key}`")))?;
            arr.iter()
                .map(|x| {
                    x.as_f64()
                        .map(|v| v as f32)
                        .ok_or_else(|| candle_core::Error::Msg(format!("`{key}` holds a non-number {x}")))
                })
                .collect()
        };
        let (min, max) = (read(format!("{name}_min"))?, read(format!("{name}_max"))?);
        if min.len() != max.len() {
            candle_core::bail!("`{name}_min` has {} entries, `{name}_max` {}", min.len(), max.len());
        }
        Ok(Self { min, max })
    }

    fn bounds(&self, like: &Tensor) -> Result<(Tensor, Tensor)> {
        let n = like.dim(D::Minus1)?;
        if n != self.min.len() {
            candle_core::bail!("min/max statistics have {} dims, the tensor {n}", self.min.len());
        }
        let min = Tensor::new(self.min.as_slice(), like.device())?.to_dtype(like.dtype())?;
        let range = Tensor::new(
            self.max.iter().zip(&self.min).map(|(a, b)| a - b).collect::<Vec<_>>().as_slice(),
            like.device(),
        )?
        .to_dtype(like.dtype())?;
        Ok((min, range))
    }

    /// `2·(x − min)/(max − min) − 1` over the last dim (spec §6 proprio normalisation).
    pub fn normalize(&self, x: &Tensor) -> Result<Tensor> {
        let (min, range) = self.bounds(x)?;
        (x.broadcast_sub(&min)?.broadcast_div(&range)? * 2.0)? - 1.0
    }

    /// `0.5·(a + 1)·(max − min) + min` over the last dim (spec §6 action un-normalisation).
    pub fn unnormalize(&self, a: &Tensor) -> Result<Tensor> {
        let (min, range) = self.bounds(a)?;
        ((a + 1.0)? * 0.5)?.broadcast_mul(&range)?.broadcast_add(&min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Layout {
        Layout {
            latent_frames: 3,
            latent_height: 2,
            latent_width: 2,
            conditioning_frames: 2,
            proprio_frame: Some(1),
            wrist_frame: None,
            primary_frame: None,
            action_frame: 2,
            future_proprio_frame: Some(2),
            future_wrist_frame: None,
            future_primary_frame: None,
            value_frame: Some(2),
            action_chunk: 2,
            action_dim: 3,
            proprio_dim: 3,
        }
    }

    #[test]
    fn tiling_is_channel_major_and_wraps() {
        let v = Tensor::new(&[[1f32, 2., 3.]], &Device::Cpu).unwrap();
        let t = tile(&v, (2, 1, 2)).unwrap();
        assert_eq!(t.dims(), &[1, 2, 1, 2]);
        assert_eq!(t.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![1., 2., 3., 1.]);
    }

    #[test]
    fn inject_then_read_back() {
        let layout = small();
        let d = &Device::Cpu;
        let latents = Tensor::arange(0f32, 24., d).unwrap().reshape((1, 2, 3, 2, 2)).unwrap();
        let actions = Tensor::new(&[[[0.5f32, -1., 0.25], [1., 0., -0.5]]], d).unwrap();
        let x = layout.inject(&latents, 2, &actions).unwrap();
        // untouched frames keep their values; frame 2 (volume 8) holds [a0..a5, a0, a1]
        assert_eq!(
            x.narrow(2, 0, 2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            latents.narrow(2, 0, 2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        let frame = x.narrow(2, 2, 1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(frame, vec![0.5, -1., 0.25, 1., 0., -0.5, 0.5, -1.]);
        // one full repeat of 6 in a frame of 8: the readout is the chunk itself
        assert_eq!(layout.read_actions(&x).unwrap().to_vec3::<f32>().unwrap(), actions.to_vec3::<f32>().unwrap());
        // proprio n = 3: ⌊8/3⌋ = 2 repeats: [(0.5+1)/2, (-1+0)/2, (0.25-0.5)/2]
        let p = layout.read_future_proprio(&x).unwrap().unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(p, vec![vec![0.75, -0.5, -0.125]]);
        // value: mean of the whole frame = (0.25 + 0.5 - 1 + ... ) / 8
        let raw = layout.read_value_raw(&x).unwrap().unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((raw - frame.iter().sum::<f32>() / 8.0).abs() < 1e-7);
        assert_eq!(
            value_from_raw(&Tensor::new(&[-0.5f32, 3.0], d).unwrap()).unwrap().to_vec1::<f32>().unwrap(),
            vec![0.25, 1.0]
        );
    }

    #[test]
    fn condition_mask_marks_leading_frames() {
        let m = small().condition_mask(2, &Device::Cpu).unwrap();
        assert_eq!(m.dims(), &[2, 1, 3, 2, 2]);
        let per_frame =
            m.mean_keepdim(4).unwrap().mean_keepdim(3).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(per_frame, vec![1., 1., 0., 1., 1., 0.]);
    }

    #[test]
    fn min_max_roundtrip() {
        let json = serde_json::json!({"actions_min": [-1.0, 0.0], "actions_max": [1.0, 4.0]});
        let mm = MinMax::from_statistics(&json, "actions").unwrap();
        let x = Tensor::new(&[[0.5f32, 1.0]], &Device::Cpu).unwrap();
        let n = mm.normalize(&x).unwrap();
        assert_eq!(n.to_vec2::<f32>().unwrap(), vec![vec![0.5, -0.5]]);
        assert_eq!(mm.unnormalize(&n).unwrap().to_vec2::<f32>().unwrap(), vec![vec![0.5, 1.0]]);
        assert!(MinMax::from_statistics(&json, "proprio").is_err());
    }

    #[test]
    fn layout_validation_names_fields() {
        let cfg = Config::libero_2b();
        let field = |l: Layout| match l.validate(&cfg).unwrap_err() {
            ConfigError::Invalid { field, .. } => field,
            e => panic!("{e}"),
        };
        assert_eq!(field(Layout { action_frame: 2, ..Layout::libero() }), "layout.action_frame");
        assert_eq!(field(Layout { proprio_frame: Some(5), ..Layout::libero() }), "layout.proprio_frame");
        assert_eq!(field(Layout { latent_height: 27, ..Layout::libero() }), "layout.latent_height");
        assert_eq!(field(Layout { conditioning_frames: 9, ..Layout::libero() }), "layout.conditioning_frames");
        assert_eq!(field(Layout { action_chunk: 2000, ..Layout::libero() }), "layout.action_chunk");
        Layout::libero().validate(&cfg).unwrap();
    }
}
