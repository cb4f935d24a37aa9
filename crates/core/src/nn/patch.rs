//! Patchify / unpatchify of video latents `[B, C, T, H, W]` with patch `(pt, ph, pw)`.
//!
//! Both Cosmos and Wan embed patches with the channel as the **slowest** feature index
//! (`f = ((c·pt + kt)·ph + kh)·pw + kw`, the flatten order of a Conv3d weight) and emit them with
//! the channel as the **fastest** index (`f = ((kt·ph + kh)·pw + kw)·C + c`; with the temporal
//! patch 1 that all three models use, this is also Cosmos's official (p1, p2, t, C) order).

use candle_core::{Result, Tensor};

/// A patch size `(pt, ph, pw)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Patch {
    pub t: usize,
    pub h: usize,
    pub w: usize,
}

impl Patch {
    pub fn volume(&self) -> usize {
        self.t * self.h * self.w
    }

    /// Patch grid `(T/pt, H/ph, W/pw)` of a latent `(T, H, W)`, or an error if it does not divide.
    pub fn grid(&self, t: usize, h: usize, w: usize) -> Result<(usize, usize, usize)> {
        if !t.is_multiple_of(self.t) || !h.is_multiple_of(self.h) || !w.is_multiple_of(self.w) {
            candle_core::bail!("latent {t}×{h}×{w} is not divisible by patch {}×{}×{}", self.t, self.h, self.w);
        }
        Ok((t / self.t, h / self.h, w / self.w))
    }
}

/// `[B, C, T, H, W]` → `[B, T', H', W', C·pt·ph·pw]`, channel slowest.
pub fn patchify(x: &Tensor, p: Patch) -> Result<Tensor> {
    let (b, c, t, h, w) = x.dims5()?;
    let (gt, gh, gw) = p.grid(t, h, w)?;
    // [B, C, gt, pt, gh, ph, gw, pw] → [B, gt, gh, gw, C, pt, ph, pw]
    x.reshape(vec![b, c, gt, p.t, gh, p.h, gw, p.w])?.permute(vec![0, 2, 4, 6, 1, 3, 5, 7])?.reshape((
        b,
        gt,
        gh,
        gw,
        c * p.volume(),
    ))
}

/// `[B, T', H', W', pt·ph·pw·C]` (channel fastest) → `[B, C, T, H, W]`.
pub fn unpatchify(x: &Tensor, p: Patch, channels: usize) -> Result<Tensor> {
    let (b, gt, gh, gw, f) = x.dims5()?;
    if f != channels * p.volume() {
        candle_core::bail!("unpatchify: {f} features ≠ {channels} channels × patch volume {}", p.volume());
    }
    // [B, gt, gh, gw, pt, ph, pw, C] → [B, C, gt, pt, gh, ph, gw, pw]
    x.reshape(vec![b, gt, gh, gw, p.t, p.h, p.w, channels])?.permute(vec![0, 7, 1, 4, 2, 5, 3, 6])?.reshape((
        b,
        channels,
        gt * p.t,
        gh * p.h,
        gw * p.w,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn feature_orders() {
        let p = Patch { t: 1, h: 2, w: 2 };
        // x[b=0, c, t=0, y, x] = 100c + 10y + x, C=2, H=W=4
        let v: Vec<f32> =
            (0..2).flat_map(|c| (0..4).flat_map(move |y| (0..4).map(move |x| (100 * c + 10 * y + x) as f32))).collect();
        let x = Tensor::from_vec(v, (1, 2, 1, 4, 4), &Device::Cpu).unwrap();
        let pt = patchify(&x, p).unwrap();
        assert_eq!(pt.dims(), &[1, 1, 2, 2, 8]);
        // patch (hp=1, wp=0): rows 2..4, cols 0..2; features c·4 + m·2 + n
        let f = pt.get(0).unwrap().get(0).unwrap().get(1).unwrap().get(0).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(f, vec![20., 21., 30., 31., 120., 121., 130., 131.]);
        // unpatchify expects channel fastest: feature (m·2 + n)·C + c
        let fast =
            Tensor::from_vec((0..8).map(|i| i as f32).collect::<Vec<_>>(), (1, 1, 1, 1, 8), &Device::Cpu).unwrap();
        let out = unpatchify(&fast, p, 2).unwrap();
        assert_eq!(out.dims(), &[1, 2, 1, 2, 2]);
        let c1 = out.get(0).unwrap().get(1).unwrap().get(0).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(c1, vec![vec![1., 3.], vec![5., 7.]]);
        assert!(patchify(&Tensor::zeros((1, 1, 1, 3, 4), candle_core::DType::F32, &Device::Cpu).unwrap(), p).is_err());
    }
}
