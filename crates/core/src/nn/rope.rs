//! Rotary position embeddings over 1-D or 3-D token grids.
//!
//! A head vector of `d` channels holds `d/2` rotation pairs. The pairs are split over the grid
//! axes (t, h, w), axis `a` owning `pairs_a` consecutive pairs with frequencies
//! `ω_j = θ_a^(−2j/(2·pairs_a))`, and pair j of axis a rotates by `pos_a·ω_j`.
//! How channels form pairs differs between models (CONVENTIONS.md):
//! Cosmos rotates halves (channel j with j + d/2), Wan-based models interleaved pairs (2j, 2j+1).
//! Each model passes its own per-axis split (the rule for head dims other than 128 differs).

use candle_core::{DType, Device, Result, Tensor};

use crate::op_times::{self, Op};

/// How the channels of a head form rotation pairs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RopePairing {
    /// Channel j pairs with j + d/2 ("rotate half").
    Halves,
    /// Channel 2j pairs with 2j + 1.
    Interleaved,
}

/// One axis of the rotation: how many pairs it owns and its base θ.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RopeAxis {
    pub pairs: usize,
    pub theta: f64,
}

/// Precision of the frequency/angle computation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RopeFreqs {
    /// Cosmos: exponent buffer `r_j = 2j/(2·pairs)` in f32 — optionally rounded to bf16 as the
    /// production checkpoint does (cosmos-policy.md §3.6) — then `θ^(−r)` and angles in f32.
    F32 { round_exponents_to_bf16: bool },
    /// Wan: frequencies and angles in f64, cos/sin cast to f32.
    F64,
}

/// Per-token rotation angles with their cos/sin, `[tokens, d/2]` (f32), and the pairing.
#[derive(Clone, Debug)]
pub struct RopeTable {
    angles: Tensor,
    cos: Tensor,
    sin: Tensor,
    pairing: RopePairing,
}

#[cfg(feature = "cuda")]
impl crate::graphs::GraphInput for RopeTable {
    fn tensors(&self) -> Vec<&Tensor> {
        vec![&self.angles, &self.cos, &self.sin]
    }
    fn deep_copy(&self) -> Result<Self> {
        use crate::graphs::fresh;
        Ok(Self { angles: fresh(&self.angles)?, cos: fresh(&self.cos)?, sin: fresh(&self.sin)?, pairing: self.pairing })
    }
}

impl RopeTable {
    /// Angles for a `(t, h, w)` grid, tokens in t-major, then h, then w order.
    pub fn grid_3d(
        axes: [RopeAxis; 3],
        grid: (usize, usize, usize),
        freqs: RopeFreqs,
        pairing: RopePairing,
        device: &Device,
    ) -> Result<Self> {
        let (nt, nh, nw) = grid;
        let tables: Vec<Vec<f64>> = axes.iter().map(|a| axis_freqs(*a, freqs)).collect();
        let half: usize = axes.iter().map(|a| a.pairs).sum();
        let mut angles = Vec::with_capacity(nt * nh * nw * half);
        for t in 0..nt {
            for h in 0..nh {
                for w in 0..nw {
                    for (pos, f) in [t, h, w].into_iter().zip(&tables) {
                        angles.extend(f.iter().map(|&w| angle(pos as f64, w, freqs)));
                    }
                }
            }
        }
        Self::from_angles(angles, nt * nh * nw, half, pairing, device)
    }

    /// Angles for 1-D positions (e.g. action slots).
    pub fn positions_1d(
        axis: RopeAxis,
        positions: &[f64],
        freqs: RopeFreqs,
        pairing: RopePairing,
        device: &Device,
    ) -> Result<Self> {
        let f = axis_freqs(axis, freqs);
        let angles = positions.iter().flat_map(|&p| f.iter().map(move |&w| angle(p, w, freqs))).collect();
        Self::from_angles(angles, positions.len(), axis.pairs, pairing, device)
    }

    fn from_angles(
        angles: Vec<f64>,
        tokens: usize,
        half: usize,
        pairing: RopePairing,
        device: &Device,
    ) -> Result<Self> {
        let a64 = Tensor::from_vec(angles, (tokens, half), device)?;
        let cos = a64.cos()?.to_dtype(DType::F32)?;
        let sin = a64.sin()?.to_dtype(DType::F32)?;
        Ok(Self { angles: a64.to_dtype(DType::F32)?, cos, sin, pairing })
    }

    /// Rotation angles `[tokens, d/2]` (radians, f32).
    pub fn angles(&self) -> &Tensor {
        &self.angles
    }

    pub fn cos(&self) -> &Tensor {
        &self.cos
    }

    pub fn sin(&self) -> &Tensor {
        &self.sin
    }

    pub fn pairing(&self) -> RopePairing {
        self.pairing
    }

    /// The same table with cos/sin held in `dtype` (bf16 speed paths).
    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        Ok(Self {
            angles: self.angles.clone(),
            cos: self.cos.to_dtype(dtype)?,
            sin: self.sin.to_dtype(dtype)?,
            pairing: self.pairing,
        })
    }

    /// Rotates `x` in f32 with the f32 tables and returns it in `x`'s dtype (the official
    /// TransformerEngine / complex128 rotations): exactly `apply(x as f32)` cast back on the CPU,
    /// one fused kernel (no casts) on CUDA.
    pub fn apply_f32(&self, x: &Tensor) -> Result<Tensor> {
        let _p = op_times::scope(Op::Rope, x);
        #[cfg(feature = "cuda")]
        {
            use super::fused::{self, Kernel};
            let dims = x.dims();
            let r = dims.len();
            let (tokens, half) = self.angles.dims2()?;
            if fused::applies(Kernel::Rope, x)
                && fused::kernel_dtype(x.dtype())
                && r >= 2
                && dims[r - 2] == tokens
                && dims[r - 1] == 2 * half
                && self.cos.dtype() == DType::F32
            {
                let interleaved = self.pairing == RopePairing::Interleaved;
                return super::cuda_kernels::rope(
                    &x.contiguous()?,
                    &self.cos.contiguous()?,
                    &self.sin.contiguous()?,
                    interleaved,
                );
            }
        }
        self.apply(&x.to_dtype(DType::F32)?)?.to_dtype(x.dtype())
    }

    /// Rotates `x` `[B, heads, tokens, d]`: pair (a, b) with angle φ → (a·cosφ − b·sinφ, a·sinφ + b·cosφ).
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let _p = op_times::scope(Op::Rope, x);
        let x = x.contiguous()?;
        let (cos, sin) = if self.cos.dtype() == x.dtype() {
            (self.cos.clone(), self.sin.clone())
        } else {
            (self.cos.to_dtype(x.dtype())?, self.sin.to_dtype(x.dtype())?)
        };
        // Fused kernels for inference; the composed (differentiable) forms when gradients are tracked.
        match (self.pairing, x.track_op()) {
            (RopePairing::Halves, false) => candle_nn::rotary_emb::rope(&x, &cos, &sin),
            (RopePairing::Halves, true) => candle_nn::rotary_emb::rope_slow(&x, &cos, &sin),
            (RopePairing::Interleaved, false) => candle_nn::rotary_emb::rope_i(&x, &cos, &sin),
            (RopePairing::Interleaved, true) => candle_nn::rotary_emb::rope_i_slow(&x, &cos, &sin),
        }
    }
}

/// `ω_j` for one axis, j = 0..pairs, in the precision's own arithmetic (returned as f64).
fn axis_freqs(axis: RopeAxis, freqs: RopeFreqs) -> Vec<f64> {
    let dim = (2 * axis.pairs) as f64;
    (0..axis.pairs)
        .map(|j| match freqs {
            RopeFreqs::F32 { round_exponents_to_bf16 } => {
                let mut r = (2 * j) as f32 / dim as f32;
                if round_exponents_to_bf16 {
                    r = half::bf16::from_f32(r).to_f32();
                }
                (axis.theta as f32).powf(-r) as f64
            }
            RopeFreqs::F64 => 1.0 / axis.theta.powf((2 * j) as f64 / dim),
        })
        .collect()
}

/// One rotation angle; in the f32 mode the product is rounded to f32 (its cos/sin are then taken
/// in f64 and rounded, within one ulp of f32 trigonometry).
fn angle(pos: f64, freq: f64, freqs: RopeFreqs) -> f64 {
    match freqs {
        RopeFreqs::F32 { .. } => ((pos as f32) * (freq as f32)) as f64,
        RopeFreqs::F64 => pos * freq,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_layout_and_frequencies() {
        let axes = [
            RopeAxis { pairs: 2, theta: 10000.0 },
            RopeAxis { pairs: 1, theta: 100.0 },
            RopeAxis { pairs: 1, theta: 100.0 },
        ];
        let t = RopeTable::grid_3d(axes, (2, 2, 3), RopeFreqs::F64, RopePairing::Interleaved, &Device::Cpu).unwrap();
        let a = t.angles().to_vec2::<f32>().unwrap();
        assert_eq!(a.len(), 12);
        // token (t=1, h=1, w=2) = index (1·2 + 1)·3 + 2 = 11: [1·1, 1·10000^(−1/2), 1·1, 2·1]
        assert_eq!(a[11], vec![1.0, 0.01, 1.0, 2.0]);
        assert_eq!(a[0], vec![0.0; 4]);
    }

    #[test]
    fn bf16_exponent_rounding_shifts_frequencies() {
        // Cosmos production: r = 40/42 rounds to 0.953125 in bf16.
        let axis = RopeAxis { pairs: 21, theta: 10000.0 };
        let exact = axis_freqs(axis, RopeFreqs::F32 { round_exponents_to_bf16: false });
        let rounded = axis_freqs(axis, RopeFreqs::F32 { round_exponents_to_bf16: true });
        assert!((rounded[20] - 10000f64.powf(-0.953125)).abs() < 1e-9);
        assert!((exact[20] - 10000f64.powf(-40.0 / 42.0)).abs() < 1e-9);
    }

    fn rotate_reference(x: &[f32], ang: &[f32], pairing: RopePairing) -> Vec<f32> {
        let d = x.len();
        let mut y = vec![0f32; d];
        for (j, &phi) in ang.iter().enumerate() {
            let (i0, i1) = match pairing {
                RopePairing::Halves => (j, j + d / 2),
                RopePairing::Interleaved => (2 * j, 2 * j + 1),
            };
            let (c, s) = (phi.cos(), phi.sin());
            y[i0] = x[i0] * c - x[i1] * s;
            y[i1] = x[i0] * s + x[i1] * c;
        }
        y
    }

    #[test]
    fn apply_matches_pairwise_rotation() {
        let axis = RopeAxis { pairs: 4, theta: 10000.0 };
        for pairing in [RopePairing::Halves, RopePairing::Interleaved] {
            let table = RopeTable::positions_1d(axis, &[0.0, 1.0, 2.5], RopeFreqs::F64, pairing, &Device::Cpu).unwrap();
            let x: Vec<f32> = (0..24).map(|i| (i as f32 * 0.37).sin()).collect();
            let xt = Tensor::from_vec(x.clone(), (1, 1, 3, 8), &Device::Cpu).unwrap();
            let y = table.apply(&xt).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let ang = table.angles().to_vec2::<f32>().unwrap();
            for tok in 0..3 {
                let want = rotate_reference(&x[tok * 8..tok * 8 + 8], &ang[tok], pairing);
                for c in 0..8 {
                    assert!((y[tok * 8 + c] - want[c]).abs() < 1e-6, "{pairing:?} token {tok} ch {c}");
                }
            }
        }
    }
}
