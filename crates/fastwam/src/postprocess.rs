//! Dataset (de)normalisation and the gripper post-processing of the LIBERO eval (spec §6.1,
//! §6.4 step 7).

use candle_core::{DType, Result, Tensor};

/// Ranges below this are only shifted, not scaled (spec §6.1).
const MIN_RANGE: f64 = 1e-4;

/// Per-dimension min/max normalisation to [−1, 1]: `y = x·scale + offset` with
/// `scale = 2/(max − min)`, `offset = −1 − 2·min/(max − min)`; a dimension whose range is below
/// 1e-4 is only shifted (`y = x − min`). Built from the dataset-stats min/max of proprio or actions.
#[derive(Clone, Debug, PartialEq)]
pub struct MinMax {
    scale: Vec<f64>,
    offset: Vec<f64>,
}

impl MinMax {
    /// From per-dimension `min` and `max` (same length, `max ≥ min`).
    pub fn new(min: &[f64], max: &[f64]) -> Result<Self> {
        if min.len() != max.len() {
            candle_core::bail!("dataset stats: {} minima but {} maxima", min.len(), max.len());
        }
        let mut scale = Vec::with_capacity(min.len());
        let mut offset = Vec::with_capacity(min.len());
        for (i, (&lo, &hi)) in min.iter().zip(max).enumerate() {
            let range = hi - lo;
            if range.is_nan() || range < 0.0 {
                candle_core::bail!("dataset stats: dimension {i} has max {hi} < min {lo}");
            }
            if range < MIN_RANGE {
                scale.push(1.0);
                offset.push(-lo);
            } else {
                scale.push(2.0 / range);
                offset.push(-1.0 - 2.0 * lo / range);
            }
        }
        Ok(Self { scale, offset })
    }

    pub fn dims(&self) -> usize {
        self.scale.len()
    }

    /// `x·scale + offset`.
    pub fn normalize(&self, x: &[f64]) -> Vec<f64> {
        x.iter().zip(&self.scale).zip(&self.offset).map(|((x, s), o)| x * s + o).collect()
    }

    /// The proprio input of the model: normalised, clamped to [−5, 5] (spec §6.1).
    pub fn normalize_proprio(&self, x: &[f64]) -> Vec<f64> {
        self.normalize(x).into_iter().map(|v| v.clamp(-5.0, 5.0)).collect()
    }

    /// `(y − offset) / scale`.
    pub fn denormalize(&self, y: &[f64]) -> Vec<f64> {
        y.iter().zip(&self.scale).zip(&self.offset).map(|((y, s), o)| (y - o) / s).collect()
    }
}

/// `sign(x)` with `sign(0) = 0` (as `torch.sign`).
fn sign(x: f64) -> f64 {
    if x > 0.0 {
        1.0
    } else if x < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Executable actions of a chunk `[S_a, action_dim]` or `[1, S_a, action_dim]` in normalised
/// units (spec §6.4 step 7): denormalise with the action stats; the last dimension (gripper)
/// `g ← sign(−(2g − 1))` (rescale, `invert_gripper_action`, `binarize_gripper`).
pub fn executable_actions(chunk: &Tensor, stats: &MinMax) -> Result<Vec<Vec<f64>>> {
    let rows: Vec<Vec<f64>> = match chunk.rank() {
        2 => chunk.to_dtype(DType::F64)?.to_vec2()?,
        3 => chunk.squeeze(0)?.to_dtype(DType::F64)?.to_vec2()?,
        _ => candle_core::bail!("action chunk must be [S_a, A] or [1, S_a, A], got {:?}", chunk.dims()),
    };
    rows.iter()
        .map(|row| {
            if row.len() != stats.dims() {
                candle_core::bail!("action chunk has {} dims, the stats {}", row.len(), stats.dims());
            }
            let mut a = stats.denormalize(row);
            if let Some(g) = a.last_mut() {
                *g = sign(-(2.0 * *g - 1.0));
            }
            Ok(a)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn min_max_round_trip_and_flat_dims() {
        let stats = MinMax::new(&[-2.0, 0.0, 5.0], &[2.0, 1.0, 5.00001]).unwrap();
        // dim 0: range 4 → x/2; dim 1: 2x − 1; dim 2: range < 1e-4 → x − 5
        assert_eq!(stats.normalize(&[1.0, 0.25, 5.5]), vec![0.5, -0.5, 0.5]);
        let back = stats.denormalize(&[0.5, -0.5, 0.5]);
        for (b, w) in back.iter().zip([1.0, 0.25, 5.5]) {
            assert!((b - w).abs() < 1e-12);
        }
        assert_eq!(stats.normalize_proprio(&[100.0, 0.0, 0.0]), vec![5.0, -1.0, -5.0]);
        assert!(MinMax::new(&[1.0], &[0.0]).is_err());
        assert!(MinMax::new(&[1.0], &[]).is_err());
    }

    #[test]
    fn gripper_is_rescaled_inverted_and_binarised() {
        // action stats: dim 0 in [0, 10], gripper in [0, 1]
        let stats = MinMax::new(&[0.0, 0.0], &[10.0, 1.0]).unwrap();
        let chunk = Tensor::new(&[[0.0f32, 1.0], [1.0, -1.0], [-1.0, 0.0]], &Device::Cpu).unwrap();
        let a = executable_actions(&chunk, &stats).unwrap();
        // gripper y → g = (y + 1)/2 → 2g − 1 = y → sign(−y)
        assert_eq!(a, vec![vec![5.0, -1.0], vec![10.0, 1.0], vec![0.0, 0.0]]);
        assert!(executable_actions(&chunk.unsqueeze(0).unwrap(), &stats).is_ok());
        assert!(executable_actions(&chunk, &MinMax::new(&[0.0], &[1.0]).unwrap()).is_err());
    }
}
