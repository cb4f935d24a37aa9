//! The parameter-free rearrangements of the Wan2.2 VAE (spec §2): 2×2 patchify / unpatchify
//! and the AvgDown3D / DupUp3D level shortcuts. All on the frame-major layout [B, T, C, H, W].

use candle_core::{Result, Tensor};

/// `y[b, t, c·p² + r·p + q, h, w] = x[b, t, c, p·h + q, p·w + r]` (channel, then the column
/// offset r, then the row offset q): `rearrange("b c f (h q) (w r) -> b (c r q) f h w")`.
pub fn patchify(x: &Tensor, p: usize) -> Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    if !h.is_multiple_of(p) || !w.is_multiple_of(p) {
        candle_core::bail!("patchify: {h}×{w} is not divisible by the patch size {p}")
    }
    let (hp, wp) = (h / p, w / p);
    // [B, T, C, H', q, W', r] → [B, T, C, r, q, H', W']
    x.reshape(&[b, t, c, hp, p, wp, p][..])?.permute(&[0, 1, 2, 6, 4, 3, 5][..])?.reshape((b, t, c * p * p, hp, wp))
}

/// The exact inverse of [`patchify`].
pub fn unpatchify(x: &Tensor, p: usize) -> Result<Tensor> {
    let (b, t, cp, h, w) = x.dims5()?;
    if !cp.is_multiple_of(p * p) {
        candle_core::bail!("unpatchify: {cp} channels are not a multiple of {}", p * p)
    }
    let c = cp / (p * p);
    // [B, T, C, r, q, H', W'] → [B, T, C, H', q, W', r]
    x.reshape(&[b, t, c, p, p, h, w][..])?.permute(&[0, 1, 2, 5, 4, 6, 3][..])?.reshape((b, t, c, h * p, w * p))
}

/// `AvgDown3D(in, out, ft, fs)`: zero-pad `(ft − T mod ft) mod ft` frames in front, fold each
/// `ft × fs × fs` block into the channels (index `c·F + (i_t·fs + i_h)·fs + i_w`, F = ft·fs²)
/// and average consecutive groups of `G = in·F/out` of them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AvgDown3d {
    out: usize,
    ft: usize,
    fs: usize,
}

impl AvgDown3d {
    /// The shortcut `cin → cout` with factors `ft` (time) and `fs` (space); `cin·F` must be a
    /// multiple of `cout` (checked by the config).
    pub fn new(cout: usize, ft: usize, fs: usize) -> Self {
        Self { out: cout, ft, fs }
    }

    /// `x` [B, T, Cin, H, W] → [B, ⌈T/ft⌉, Cout, H/fs, W/fs].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (ft, fs) = (self.ft, self.fs);
        let (_, t, cin, _, _) = x.dims5()?;
        if ft * fs == 1 && cin == self.out {
            return Ok(x.clone());
        }
        let x = x.pad_with_zeros(1, (ft - t % ft) % ft, 0)?;
        let (b, t, c, h, w) = x.dims5()?;
        let (t2, h2, w2) = (t / ft, h / fs, w / fs);
        let group = c * ft * fs * fs / self.out;
        // [B, T', i_t, C, H', i_h, W', i_w] → [B, T', C, i_t, i_h, i_w, H', W']
        x.reshape(&[b, t2, ft, c, h2, fs, w2, fs][..])?
            .permute(&[0, 1, 3, 2, 5, 7, 4, 6][..])?
            .reshape(&[b, t2, self.out, group, h2, w2][..])?
            .mean(3)
    }
}

/// `DupUp3D(in, out, ft, fs)`: repeat every channel `R = out·F/in` times, read the `out·F`
/// channels as `(o, i_t, i_h, i_w)` (o slowest) and scatter them to time `t·ft + i_t`, row
/// `h·fs + i_h`, column `w·fs + i_w`; over the whole sequence the first `ft − 1` frames are
/// dropped (the `first_chunk` rule, spec §4.5).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DupUp3d {
    out: usize,
    ft: usize,
    fs: usize,
}

impl DupUp3d {
    /// The shortcut `cin → cout`; `cout·F` must be a multiple of `cin` (checked by the config).
    pub fn new(cout: usize, ft: usize, fs: usize) -> Self {
        Self { out: cout, ft, fs }
    }

    /// `x` [B, T, Cin, H, W] → [B, ft·T − (ft − 1), Cout, fs·H, fs·W].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (ft, fs, out) = (self.ft, self.fs, self.out);
        let (b, t, cin, h, w) = x.dims5()?;
        let repeats = out * ft * fs * fs / cin;
        let x = x.unsqueeze(3)?.broadcast_as(&[b, t, cin, repeats, h, w][..])?;
        // [B, T, o, i_t, i_h, i_w, H, W] → [B, T, i_t, o, H, i_h, W, i_w]
        let y = x.reshape(&[b, t, out, ft, fs, fs, h, w][..])?.permute(&[0, 1, 3, 2, 6, 4, 7, 5][..])?.reshape((
            b,
            t * ft,
            out,
            h * fs,
            w * fs,
        ))?;
        y.narrow(1, ft - 1, t * ft - (ft - 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::tensor;
    use candle_core::IndexOp;

    fn flat5(x: &Tensor) -> (Vec<f32>, [usize; 5]) {
        let d = x.dims5().unwrap();
        (x.flatten_all().unwrap().to_vec1::<f32>().unwrap(), [d.0, d.1, d.2, d.3, d.4])
    }

    fn at(v: &(Vec<f32>, [usize; 5]), i: [usize; 5]) -> f32 {
        let d = v.1;
        v.0[(((i[0] * d[1] + i[1]) * d[2] + i[2]) * d[3] + i[3]) * d[4] + i[4]]
    }

    #[test]
    fn patchify_follows_the_index_formula_and_inverts() {
        let x = tensor(&[2, 3, 3, 4, 6], 41);
        let y = patchify(&x, 2).unwrap();
        assert_eq!(y.dims(), &[2, 3, 12, 2, 3]);
        let (xv, yv) = (flat5(&x), flat5(&y));
        for b in 0..2 {
            for t in 0..3 {
                for c in 0..3 {
                    for h in 0..2 {
                        for w in 0..3 {
                            for q in 0..2 {
                                for r in 0..2 {
                                    assert_eq!(
                                        at(&yv, [b, t, c * 4 + r * 2 + q, h, w]),
                                        at(&xv, [b, t, c, 2 * h + q, 2 * w + r])
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
        let back = unpatchify(&y, 2).unwrap();
        assert_eq!(flat5(&back).0, xv.0);
        assert!(patchify(&x.narrow(3, 0, 3).unwrap(), 2).is_err());
    }

    #[test]
    fn avg_down_groups_and_pads_in_front() {
        // in 2 → out 4 with ft 2, fs 2: F = 8, G = 4
        let (cin, cout, t, h, w) = (2, 4, 3, 4, 2);
        let x = tensor(&[1, t, cin, h, w], 42);
        let y = AvgDown3d::new(cout, 2, 2).forward(&x).unwrap();
        assert_eq!(y.dims(), &[1, 2, cout, h / 2, w / 2]);
        let (xv, yv) = (flat5(&x), flat5(&y));
        // padded frame p = original p − 1 (one zero frame in front)
        let xp = |tp: usize, c: usize, i: usize, j: usize| if tp == 0 { 0.0 } else { at(&xv, [0, tp - 1, c, i, j]) };
        for t2 in 0..2 {
            for o in 0..cout {
                for i in 0..h / 2 {
                    for j in 0..w / 2 {
                        let mut s = 0.0;
                        for g in 0..4 {
                            let flat = o * 4 + g; // = c·8 + (it·2 + ih)·2 + iw
                            let (c, rest) = (flat / 8, flat % 8);
                            let (it, ih, iw) = (rest / 4, (rest / 2) % 2, rest % 2);
                            s += xp(2 * t2 + it, c, 2 * i + ih, 2 * j + iw);
                        }
                        let got = at(&yv, [0, t2, o, i, j]);
                        assert!((got - s / 4.0).abs() < 1e-6, "{got} vs {}", s / 4.0);
                    }
                }
            }
        }
        // ft = fs = 1 with equal widths is the identity shortcut of the last level
        assert_eq!(flat5(&AvgDown3d::new(cin, 1, 1).forward(&x).unwrap()).0, xv.0);
    }

    #[test]
    fn dup_up_scatters_repeats_and_drops_the_first_frames() {
        // in 4 → out 2 with ft 2, fs 2: F = 8, R = 4
        let (cin, cout, t, h, w) = (4, 2, 2, 2, 3);
        let x = tensor(&[1, t, cin, h, w], 43);
        let y = DupUp3d::new(cout, 2, 2).forward(&x).unwrap();
        assert_eq!(y.dims(), &[1, 2 * t - 1, cout, 2 * h, 2 * w]);
        let (xv, yv) = (flat5(&x), flat5(&y));
        for tf in 0..2 * t {
            for o in 0..cout {
                for r in 0..2 * h {
                    for col in 0..2 * w {
                        let (ti, it, hi, ih, wi, iw) = (tf / 2, tf % 2, r / 2, r % 2, col / 2, col % 2);
                        let flat = ((o * 2 + it) * 2 + ih) * 2 + iw; // (o, i_t, i_h, i_w)
                        let want = at(&xv, [0, ti, flat / 4, hi, wi]); // repeat_interleave by R = 4
                        if tf >= 1 {
                            assert_eq!(at(&yv, [0, tf - 1, o, r, col]), want);
                        }
                    }
                }
            }
        }
        // ft = 1: nothing dropped
        assert_eq!(DupUp3d::new(2, 1, 2).forward(&x.i((.., 0..1)).unwrap()).unwrap().dims(), &[1, 1, 2, 4, 6]);
    }
}
