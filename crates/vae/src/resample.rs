//! `Resample` (spec §2) with the all-at-once temporal rules of spec §4.3–4.4.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::conv::{CausalConv3d, Conv2d, TimeDownConv};
use crate::resume::{FeatCache, Resumable};

/// Spatial ×2 up or ↓2 down per frame, optionally with a temporal ×2 (`…3d` modes).
#[derive(Clone, Debug)]
pub enum Resample {
    /// `upsample2d` / `upsample3d`: (time_conv, then) nearest ×2 and a 3×3 conv `dim → cout`.
    Up { conv: Conv2d, time_conv: Option<CausalConv3d> },
    /// `downsample2d` / `downsample3d`: ZeroPad (0,1,0,1) and a 3×3 stride-2 conv (then
    /// time_conv).
    Down { conv: Conv2d, time_conv: Option<TimeDownConv> },
}

impl Resample {
    /// `upsample{2,3}d(dim)` with spatial output width `cout` (Wan2.1: dim/2, Wan2.2: dim).
    /// Keys `resample.1.*`, `time_conv.*` (3d: `[2·dim, dim, 3, 1, 1]`).
    pub fn up(dim: usize, cout: usize, temporal: bool, vb: VarBuilder) -> Result<Self> {
        let conv = Conv2d::new(dim, cout, 3, 1, 1, vb.pp("resample.1"))?;
        let time_conv =
            if temporal { Some(CausalConv3d::new(dim, 2 * dim, 3, 1, 0, vb.pp("time_conv"))?) } else { None };
        Ok(Self::Up { conv, time_conv })
    }

    /// `downsample{2,3}d(dim)`. Keys `resample.1.*`, `time_conv.*` (3d: `[dim, dim, 3, 1, 1]`).
    pub fn down(dim: usize, temporal: bool, vb: VarBuilder) -> Result<Self> {
        let conv = Conv2d::new(dim, dim, 3, 0, 2, vb.pp("resample.1"))?;
        let time_conv = if temporal { Some(TimeDownConv::new(dim, vb.pp("time_conv"))?) } else { None };
        Ok(Self::Down { conv, time_conv })
    }
}

impl Module for Resample {
    /// `x` [B, T, C, H, W] → up: [B, T', C', 2H, 2W] with T' = 1 + 2(T−1) in 3d mode;
    /// down: [B, T', C, H/2, W/2] with T' = 1 + (T−1)/2 in 3d mode (T odd).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Self::Up { conv, time_conv } => {
                let x = match time_conv {
                    Some(tc) => upsample_time(tc, x)?,
                    None => x.clone(),
                };
                per_frame(&x, |f| {
                    let (_, _, h, w) = f.dims4()?;
                    conv.forward(&f.upsample_nearest2d(2 * h, 2 * w)?)
                })
            }
            Self::Down { conv, time_conv } => {
                let y = down_spatial(conv, x)?;
                match time_conv {
                    Some(tc) => tc.forward(&y),
                    None => Ok(y),
                }
            }
        }
    }
}

impl Resumable for Resample {
    /// The down modes: the spatial conv is per frame, the time_conv carries its last input
    /// frame. The up modes belong to the decoder, which does not resume.
    fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        match self {
            Self::Down { conv, time_conv } => {
                let y = down_spatial(conv, x)?;
                match time_conv {
                    Some(tc) => tc.forward_cached(&y, cache),
                    None => Ok(y),
                }
            }
            Self::Up { .. } => {
                candle_core::bail!("resumable forward: an upsample belongs to the decoder, which does not resume")
            }
        }
    }
}

/// ZeroPad (0, 1, 0, 1) and the 3×3 stride-2 conv on every frame.
fn down_spatial(conv: &Conv2d, x: &Tensor) -> Result<Tensor> {
    per_frame(x, |f| conv.forward(&f.pad_with_zeros(2, 0, 1)?.pad_with_zeros(3, 0, 1)?))
}

/// Runs a 4-D op on every frame of `x` [B, T, C, H, W] at once (time folded into the batch).
fn per_frame(x: &Tensor, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    let y = f(&x.reshape((b * t, c, h, w))?)?;
    let (_, c2, h2, w2) = y.dims4()?;
    y.reshape((b, t, c2, h2, w2))
}

/// spec §4.4: frame 0 passes through alone; frames 1.. run through the causal time conv as a
/// sequence of their own (two zero frames in front) and each yields two sub-frames, channel
/// block `j` (channels `j·C..(j+1)·C`) becoming frame `2t + j`. T → 1 + 2(T−1).
fn upsample_time(time_conv: &CausalConv3d, x: &Tensor) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    if t == 1 {
        return Ok(x.clone());
    }
    let rest = time_conv.forward(&x.narrow(1, 1, t - 1)?)?.reshape((b, 2 * (t - 1), c, h, w))?;
    Tensor::cat(&[x.narrow(1, 0, 1)?, rest], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{max_abs_diff, tensor, vb_of};
    use candle_core::{DType, IndexOp};

    /// One frame through the (3,1,1) time conv given its three input frames (None = zero).
    fn time_conv_ref(w: &Tensor, b: &Tensor, frames: [Option<Tensor>; 3]) -> Tensor {
        let (co, ci) = (w.dim(0).unwrap(), w.dim(1).unwrap());
        let mut acc = b.reshape((co, 1)).unwrap();
        for (tau, f) in frames.iter().enumerate() {
            if let Some(f) = f {
                let (_, h, wd) = f.dims3().unwrap();
                let wt = w.narrow(2, tau, 1).unwrap().reshape((co, ci)).unwrap();
                acc = acc.broadcast_add(&wt.matmul(&f.reshape((ci, h * wd)).unwrap()).unwrap()).unwrap();
            }
        }
        acc
    }

    #[test]
    fn upsample3d_time_rule() {
        let (c, t, h, w) = (2, 4, 2, 3);
        let tw = tensor(&[2 * c, c, 3, 1, 1], 21);
        let tb = tensor(&[2 * c], 22);
        let cw = tensor(&[c, c, 3, 3], 23);
        let cb = tensor(&[c], 24);
        let vb = vb_of(vec![
            ("time_conv.weight", tw.clone()),
            ("time_conv.bias", tb.clone()),
            ("resample.1.weight", cw),
            ("resample.1.bias", cb),
        ]);
        let r = Resample::up(c, c, true, vb).unwrap();
        let Resample::Up { time_conv: Some(tc), .. } = &r else { unreachable!() };
        let x = tensor(&[1, t, c, h, w], 25);
        let up = upsample_time(tc, &x).unwrap();
        assert_eq!(up.dims(), &[1, 1 + 2 * (t - 1), c, h, w]);
        assert_eq!(max_abs_diff(&up.i((.., 0)).unwrap(), &x.i((.., 0)).unwrap()), 0.0, "frame 0 passes through");
        // frames 1.. form their own causal sequence: x₀ is not context
        let frame = |i: usize| if i >= 1 { Some(x.i((0, i)).unwrap()) } else { None };
        for s in 1..t {
            let inputs = [s.checked_sub(2).and_then(frame), s.checked_sub(1).and_then(frame), frame(s)];
            let y = time_conv_ref(&tw, &tb, inputs); // [2C, HW]
            for j in 0..2 {
                let got = up.i((0, 1 + 2 * (s - 1) + j)).unwrap().reshape((c, h * w)).unwrap();
                assert!(max_abs_diff(&got, &y.narrow(0, j * c, c).unwrap()) < 1e-5, "sub-frame {j} of frame {s}");
            }
        }
        // the spatial part doubles H and W by nearest neighbour (source index ⌊dst/2⌋)
        let out = r.forward(&x).unwrap();
        assert_eq!(out.dims(), &[1, 1 + 2 * (t - 1), c, 2 * h, 2 * w]);
        let one = Resample::up(
            c,
            c,
            false,
            vb_of(vec![("resample.1.weight", tensor(&[c, c, 3, 3], 1)), ("resample.1.bias", tensor(&[c], 2))]),
        )
        .unwrap();
        let frame0 = x.i((.., 0..1)).unwrap();
        assert_eq!(one.forward(&frame0).unwrap().dims(), &[1, 1, c, 2 * h, 2 * w]);
        let up2 = frame0.reshape((1, c, h, w)).unwrap().upsample_nearest2d(2 * h, 2 * w).unwrap();
        for (i, j) in [(0, 0), (1, 1), (3, 5), (2, 4)] {
            let a = up2.i((0, .., i, j)).unwrap();
            let b = frame0.i((0, 0, .., i / 2, j / 2)).unwrap();
            assert_eq!(max_abs_diff(&a, &b), 0.0);
        }
    }

    #[test]
    fn downsample_pads_right_and_bottom_then_halves() {
        let (c, h, w) = (2, 4, 6);
        let cw = tensor(&[c, c, 3, 3], 31);
        let cb = tensor(&[c], 32);
        let r =
            Resample::down(c, false, vb_of(vec![("resample.1.weight", cw.clone()), ("resample.1.bias", cb.clone())]))
                .unwrap();
        let x = tensor(&[1, 3, c, h, w], 33);
        let y = r.forward(&x).unwrap();
        assert_eq!(y.dims(), &[1, 3, c, h / 2, w / 2]);
        // output (i, j) reads rows 2i..2i+3, cols 2j..2j+3 of the input padded with a zero
        // row at the bottom and a zero column at the right
        let xv = x.to_dtype(DType::F64).unwrap();
        let (wv, bv) = (cw.to_dtype(DType::F64).unwrap(), cb.to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap());
        for (ti, o, i, j) in [(0, 0, 0, 0), (1, 1, 1, 2), (2, 0, 1, 1)] {
            let mut acc = bv[o];
            for ci in 0..c {
                for a in 0..3 {
                    for bb in 0..3 {
                        let (si, sj) = (2 * i + a, 2 * j + bb);
                        if si < h && sj < w {
                            acc += xv.i((0, ti, ci, si, sj)).unwrap().to_scalar::<f64>().unwrap()
                                * wv.i((o, ci, a, bb)).unwrap().to_scalar::<f64>().unwrap();
                        }
                    }
                }
            }
            let got = y.i((0, ti, o, i, j)).unwrap().to_scalar::<f32>().unwrap() as f64;
            assert!((got - acc).abs() < 1e-5, "{got} vs {acc}");
        }
    }
}
