//! Fast-WAM's rotary embeddings (spec §2): interleaved pairs `(x[2j], x[2j+1])`, frequencies and
//! angles in f64, the same angles for every head.

use candle_core::{Device, Result};
use wamachine_core::nn::{RopeAxis, RopeFreqs, RopePairing, RopeTable};

const THETA: f64 = 10000.0;

/// The video split of a head of `head_dim` channels over (frame, height, width): chunks of
/// `d − 2⌊d/3⌋`, `⌊d/3⌋`, `⌊d/3⌋` real dims (44/42/42 for d = 128), each with its own base
/// `10000^(−2j/chunk)`. `Config::validate` requires ⌊d/3⌋ even (whole pairs per chunk); then
/// the split coincides with Wan's `d − 4⌊d/6⌋, 2⌊d/6⌋, 2⌊d/6⌋`.
pub fn video_axes(head_dim: usize) -> [RopeAxis; 3] {
    let side = head_dim / 3;
    let frame = head_dim - 2 * side;
    [frame, side, side].map(|dims| RopeAxis { pairs: dims / 2, theta: THETA })
}

/// 3-D table over the patch grid `(F, H_g, W_g)`, tokens frame-major, then row, then column.
pub fn video_rope(head_dim: usize, grid: (usize, usize, usize), device: &Device) -> Result<RopeTable> {
    RopeTable::grid_3d(video_axes(head_dim), grid, RopeFreqs::F64, RopePairing::Interleaved, device)
}

/// 1-D table over action positions 0..horizon: `θ_j = p·10000^(−2j/d)`, j = 0..d/2.
pub fn action_rope(head_dim: usize, horizon: usize, device: &Device) -> Result<RopeTable> {
    let positions: Vec<f64> = (0..horizon).map(|p| p as f64).collect();
    RopeTable::positions_1d(
        RopeAxis { pairs: head_dim / 2, theta: THETA },
        &positions,
        RopeFreqs::F64,
        RopePairing::Interleaved,
        device,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_rule() {
        let pairs = |d| video_axes(d).map(|a| a.pairs);
        assert_eq!(pairs(128), [22, 21, 21]); // 44 / 42 / 42 real dims
        assert_eq!(pairs(32), [6, 5, 5]); // 12 / 10 / 10 (golden config)
        assert_eq!(pairs(24), [4, 4, 4]);
        assert_eq!(pairs(44), [8, 7, 7]); // 16 / 14 / 14: odd pair counts are fine
    }

    #[test]
    fn video_angles_follow_the_spec() {
        let t = video_rope(128, (3, 7, 14), &Device::Cpu).unwrap();
        let a = t.angles().to_vec2::<f32>().unwrap();
        assert_eq!(a.len(), 294);
        // token (f=2, h=3, w=5) = (2·7 + 3)·14 + 5
        let row = &a[(2 * 7 + 3) * 14 + 5];
        assert_eq!(row.len(), 64);
        for (j, &got) in row.iter().enumerate() {
            let want = match j {
                0..=21 => 2.0 * 10000f64.powf(-2.0 * j as f64 / 44.0),
                22..=42 => 3.0 * 10000f64.powf(-2.0 * (j - 22) as f64 / 42.0),
                _ => 5.0 * 10000f64.powf(-2.0 * (j - 43) as f64 / 42.0),
            };
            assert!((got as f64 - want).abs() < 1e-6 * want.max(1.0), "pair {j}");
        }
    }

    #[test]
    fn action_angles_follow_the_spec() {
        let t = action_rope(128, 32, &Device::Cpu).unwrap();
        let a = t.angles().to_vec2::<f32>().unwrap();
        for (p, j) in [(0usize, 0usize), (31, 0), (7, 13), (31, 63)] {
            let want = p as f64 * 10000f64.powf(-2.0 * j as f64 / 128.0);
            assert!((a[p][j] as f64 - want).abs() < 1e-5, "p {p} j {j}");
        }
    }
}
