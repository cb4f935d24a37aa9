//! Trajectory Remapping (wamachine-profiles.md §1): the replan state retained per track and the
//! initialization of the next replan from it.
//!
//! Retained per track: the final denoised output x̄ and the direction
//! `d = N((x_r − x̄)/σ_r)`, `N(v) = v / sqrt(mean(v²))` with the mean over the track's
//! normalization scope (the slots that carry trajectory information). The remap operator A
//! shifts slots towards the front by the track's shift (target slot j ← source slot j + shift);
//! the target mask M is the set of slots whose source lies in the scope. Initialization at the
//! entry stage b0: `x[j] = A(x̄)[j] + σ_b0·A(d)[j]` on M, the fresh latent `σ_b0·ε` elsewhere.
//!
//! Everything stays on the device: the unit-RMS division uses the RMS as a tensor (a zero RMS
//! gives d = 0 on the scope), and the init is a concatenation of narrowed pieces, so the fresh
//! slots keep the fresh latent's exact values.

use std::ops::Range;

use candle_core::{DType, Tensor};

/// The resolved TR layout of one track.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TrackLayout {
    pub time_axis: usize,
    pub slots: usize,
    /// Normalization scope (source slots carrying information).
    pub scope: Range<usize>,
    pub shift: usize,
    /// Whether the track is remapped at all.
    pub remap: bool,
}

impl TrackLayout {
    /// M: the target slots j with `j + shift` in the scope (a contiguous range, maybe empty).
    pub fn target_mask(&self) -> Range<usize> {
        let start = self.scope.start.saturating_sub(self.shift);
        let end = self.scope.end.saturating_sub(self.shift).min(self.slots);
        start..end.max(start)
    }
}

/// The retained state of one track: x̄ and d (full track shape, the solver's state dtype).
#[derive(Clone, Debug)]
pub struct Retained {
    pub endpoint: Tensor,
    pub direction: Tensor,
}

/// `N(v)`: v divided by its RMS over the scope slots of `axis` (the whole tensor is scaled; a
/// zero RMS yields zeros).
pub fn unit_rms(v: &Tensor, axis: usize, scope: Range<usize>) -> candle_core::Result<Tensor> {
    let inside = v.narrow(axis, scope.start, scope.len())?;
    let rms = inside.sqr()?.mean_all()?.sqrt()?;
    let floor = if v.dtype() == DType::F64 { 1e-300 } else { 1e-30 };
    let rms = rms.maximum(floor)?;
    v.broadcast_div(&rms)
}

/// Retains x̄ and `d = N((x_r − x̄)/σ_r)` over the scope.
pub fn retain(x_r: &Tensor, x_bar: &Tensor, sigma_r: f64, layout: &TrackLayout) -> candle_core::Result<Retained> {
    let x_r = x_r.to_dtype(x_bar.dtype())?;
    let v = (x_r - x_bar)?.affine(1.0 / sigma_r, 0.0)?;
    let direction = unit_rms(&v, layout.time_axis, layout.scope.clone())?;
    Ok(Retained { endpoint: x_bar.clone(), direction })
}

/// `A(t)` restricted to M: source slots `M.start + shift .. M.end + shift`.
pub fn remap(t: &Tensor, layout: &TrackLayout) -> candle_core::Result<Tensor> {
    let m = layout.target_mask();
    t.narrow(layout.time_axis, m.start + layout.shift, m.len())
}

/// The entry latent at σ_b0: `A(x̄) + σ_b0·A(d)` on M, `fresh` (= σ_b0·ε, the model's fresh
/// latent) elsewhere, in the retained dtype.
pub fn init(retained: &Retained, sigma_b0: f64, fresh: &Tensor, layout: &TrackLayout) -> candle_core::Result<Tensor> {
    let m = layout.target_mask();
    let fresh = fresh.to_dtype(retained.endpoint.dtype())?;
    if m.is_empty() {
        return Ok(fresh);
    }
    let axis = layout.time_axis;
    let carried = (remap(&retained.endpoint, layout)? + remap(&retained.direction, layout)?.affine(sigma_b0, 0.0)?)?;
    let mut pieces = Vec::with_capacity(3);
    if m.start > 0 {
        pieces.push(fresh.narrow(axis, 0, m.start)?);
    }
    pieces.push(carried);
    if m.end < layout.slots {
        pieces.push(fresh.narrow(axis, m.end, layout.slots - m.end)?);
    }
    Tensor::cat(&pieces, axis)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn layout(slots: usize, scope: Range<usize>, shift: usize) -> TrackLayout {
        TrackLayout { time_axis: 0, slots, scope, shift, remap: true }
    }

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn masks() {
        assert_eq!(layout(32, 0..32, 10).target_mask(), 0..22, "Fast-WAM action");
        assert_eq!(layout(9, 4..9, 0).target_mask(), 4..9, "Cosmos generated frames");
        assert_eq!(layout(3, 1..3, 0).target_mask(), 1..3, "video frames 1..");
        assert_eq!(layout(8, 0..8, 10).target_mask(), 0..0, "shift past the chunk");
        assert_eq!(layout(8, 4..8, 2).target_mask(), 2..6);
    }

    #[test]
    fn unit_rms_by_hand() {
        // scope (3, 4): rms = sqrt((9 + 16)/2) = sqrt(12.5) = 3.5355339; the outside slot is scaled too.
        let v = t(&[7.0, 3.0, 4.0]);
        let n = unit_rms(&v, 0, 1..3).unwrap().to_vec1::<f32>().unwrap();
        let r = 12.5f32.sqrt();
        assert!(close(&n, &[7.0 / r, 3.0 / r, 4.0 / r]), "{n:?}");
        // zero on the scope → zeros, no NaN
        let z = unit_rms(&t(&[1.0, 0.0, 0.0]), 0, 1..3).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(&z[1..], &[0.0, 0.0]);
        // 2-D along axis 1: scope column 1 → rms over (2, 4) = sqrt(10)
        let m = Tensor::new(&[[1.0f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap();
        let n = unit_rms(&m, 1, 1..2).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let r = 10f32.sqrt();
        assert!(close(&n, &[1.0 / r, 2.0 / r, 3.0 / r, 4.0 / r]));
    }

    #[test]
    fn retain_then_init_with_shift_and_mask() {
        // 4 slots, scope all, shift 1: M = 0..3, slot 3 fresh.
        let l = layout(4, 0..4, 1);
        let x_bar = t(&[1.0, 2.0, 3.0, 4.0]);
        let x_r = t(&[3.0, 2.0, 3.0, 2.0]); // σ_r = 2: v = (1, 0, 0, −1), rms = sqrt(0.5)
        let r = retain(&x_r, &x_bar, 2.0, &l).unwrap();
        let s = 0.5f32.sqrt();
        assert!(close(&r.direction.to_vec1::<f32>().unwrap(), &[1.0 / s, 0.0, 0.0, -1.0 / s]));
        let fresh = t(&[10.0, 20.0, 30.0, 40.0]);
        let x = init(&r, 0.5, &fresh, &l).unwrap().to_vec1::<f32>().unwrap();
        // x[j] = x̄[j+1] + 0.5·d[j+1] for j < 3; x[3] = fresh[3].
        assert!(close(&x, &[2.0, 3.0, 4.0 - 0.5 / s, 40.0]), "{x:?}");
    }

    #[test]
    fn init_keeps_fresh_slots_exact_and_casts() {
        // Cosmos-like: scope 2..4 of 4 slots, f64 retained state, f32 fresh noise.
        let l = layout(4, 2..4, 0);
        let r = Retained {
            endpoint: Tensor::new(&[0.0f64, 0.0, 1.0, 2.0], &Device::Cpu).unwrap(),
            direction: Tensor::new(&[0.0f64, 0.0, 1.0, -1.0], &Device::Cpu).unwrap(),
        };
        let fresh = t(&[0.1, 0.2, 0.3, 0.4]);
        let x = init(&r, 3.0, &fresh, &l).unwrap();
        assert_eq!(x.dtype(), DType::F64);
        assert_eq!(x.to_vec1::<f64>().unwrap(), vec![0.1f32 as f64, 0.2f32 as f64, 4.0, -1.0]);
        // empty mask: the fresh latent itself
        let l = layout(4, 2..4, 4);
        assert_eq!(init(&r, 3.0, &fresh, &l).unwrap().to_vec1::<f64>().unwrap()[3], 0.4f32 as f64);
    }
}
