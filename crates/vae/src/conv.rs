//! Convolutions on the frame-major layout `[B, T, C, H, W]` used inside this crate.
//!
//! candle has no conv3d: on the CPU [`CausalConv3d`] is built from one conv2d (or, for 1×1
//! kernels, one batched matmul) over all frames with every needed temporal tap stacked on the
//! output channels, followed by a shifted sum over time (spec §7, decomposition with `kt` taps).
//! On CUDA the same sum runs as cuDNN conv2ds accumulated in place
//! ([`wamachine_core::nn::video::causal_conv`]).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::video;

use crate::resume::{FeatCache, Resumable};

/// A weight made tap-/row-major by a permutation. Real weights are contiguous and get copied
/// once here; a strided placeholder (the zero-cost tensors of `MetaBackend`) stays a view, since
/// copying it would allocate the full tensor. Both give the same values.
fn rearranged(weight: &Tensor, view: Tensor) -> Result<Tensor> {
    if weight.is_contiguous() {
        view.contiguous()
    } else {
        Ok(view)
    }
}

/// `x` [N, Cin, H, W] convolved with `w` [Cout, Cin, kh, kw] (no bias); a 1×1 kernel with
/// stride 1 and no padding runs as one batched matmul with no layout copies.
pub(crate) fn conv2d(x: &Tensor, w: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    let (cout, cin, kh, kw) = w.dims4()?;
    if (kh, kw, padding, stride) == (1, 1, 0, 1) {
        let (n, _, h, wd) = x.dims4()?;
        let w = w.reshape((cout, cin))?.unsqueeze(0)?.broadcast_as((n, cout, cin))?;
        return w.matmul(&x.reshape((n, cin, h * wd))?)?.reshape((n, cout, h, wd));
    }
    x.conv2d(w, padding, stride, 1, 1)
}

/// A per-frame 2-D convolution with bias (`nn.Conv2d` of the checkpoint), square kernel.
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: Tensor,
    /// `[1, cout, cin, k, k]`: the weight as a one-tap causal conv (a view).
    taps: Tensor,
    bias: Tensor,
    padding: usize,
    stride: usize,
}

impl Conv2d {
    /// Weight `[cout, cin, k, k]` and bias `[cout]` under `vb`.
    pub fn new(cin: usize, cout: usize, k: usize, padding: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((cout, cin, k, k), "weight")?;
        let taps = weight.unsqueeze(0)?;
        let bias = vb.get(cout, "bias")?.reshape((cout, 1, 1))?;
        Ok(Self { weight, taps, bias, padding, stride })
    }
}

impl Module for Conv2d {
    /// `x` [N, Cin, H, W] → [N, Cout, H', W'].
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let frames = x.reshape((n, 1, c, h, w))?;
        if let Some(y) = video::causal_conv(&frames, &self.taps, &self.bias, None, (self.padding, self.stride), 0)? {
            return y.squeeze(1);
        }
        conv2d(x, &self.weight, self.padding, self.stride)?.broadcast_add(&self.bias)
    }
}

/// `CausalConv3d(Cin, Cout, (kt, k, k), padding=(pt, p, p))` with `2·pt = kt − 1` (every causal
/// conv of stride 1 in these VAEs: k3 p1, k1 p0, time kernels (3,1,1) p (1,0,0)), spec §2.
///
/// Time is zero-padded by `kt − 1` frames in front only, so output frame `t` sees input frames
/// `t − kt + 1 ..= t`; the spatial padding is symmetric. Over `T` frames:
/// `y[t] = b + Σ_τ conv2d(x[t − (kt − 1 − τ)], W[:, :, τ])` with out-of-range frames zero
/// (spec §7). All frames run at once: the taps that see any real frame — a suffix `τ ≥ kt − T`,
/// i.e. only the last tap for a 1-frame input — go through one conv2d with their weights
/// stacked on the output channels, then each tap's output is shifted in time and summed.
#[derive(Clone, Debug)]
pub struct CausalConv3d {
    /// Tap-major weight `[kt, Cout, Cin, kh, kw]`: any suffix of taps is one contiguous
    /// conv2d weight.
    taps: Tensor,
    bias: Tensor,
    padding: usize,
}

impl CausalConv3d {
    /// Weight `[cout, cin, kt, k, k]` and bias `[cout]` under `vb`; `padding` is the spatial
    /// padding (the temporal one is causal, `kt − 1` frames).
    pub fn new(cin: usize, cout: usize, kt: usize, k: usize, padding: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((cout, cin, kt, k, k), "weight")?;
        let taps = rearranged(&weight, weight.permute((2, 0, 1, 3, 4))?)?;
        let bias = vb.get(cout, "bias")?.reshape((cout, 1, 1))?;
        Ok(Self { taps, bias, padding })
    }

    /// `conv(x) + residual` (the residual block's last conv and its shortcut), fused on CUDA.
    pub fn forward_add(&self, x: &Tensor, residual: &Tensor) -> Result<Tensor> {
        self.conv(x, 0, Some(residual))
    }

    /// The output frames `first..T` of `forward(x)` (`+ residual`): on CUDA one fused call that
    /// does not compute the frames before `first`, on the CPU [`Self::composed`].
    fn conv(&self, x: &Tensor, first: usize, residual: Option<&Tensor>) -> Result<Tensor> {
        if let Some(y) = video::causal_conv(x, &self.taps, &self.bias, residual, (self.padding, 1), first)? {
            return Ok(y);
        }
        let mut y = self.composed(x)?;
        if first > 0 {
            y = y.narrow(1, first, y.dim(1)? - first)?;
        }
        match residual {
            Some(r) => y + r,
            None => Ok(y),
        }
    }

    /// The candle composition of the type docs: `x` [B, T, Cin, H, W] → [B, T, Cout, H', W'].
    fn composed(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, cin, h, w) = x.dims5()?;
        let (kt, cout, _, kh, kw) = self.taps.dims5()?;
        let first = kt.saturating_sub(t);
        let n = kt - first;
        let weight = self.taps.narrow(0, first, n)?.reshape((n * cout, cin, kh, kw))?;
        let y = conv2d(&x.reshape((b * t, cin, h, w))?, &weight, self.padding, 1)?;
        let (ho, wo) = (y.dim(2)?, y.dim(3)?);
        let y = y.reshape((b, t, n, cout, ho, wo))?;
        // the last tap (shift 0) reads the current frame; tap τ reads kt − 1 − τ frames back
        let mut out = y.narrow(2, n - 1, 1)?.squeeze(2)?.broadcast_add(&self.bias)?;
        for j in 0..n - 1 {
            let shift = n - 1 - j;
            let tap = y.narrow(2, j, 1)?.squeeze(2)?.narrow(1, 0, t - shift)?;
            out = (out + tap.pad_with_zeros(1, shift, 0)?)?;
        }
        Ok(out)
    }
}

impl Module for CausalConv3d {
    /// `x` [B, T, Cin, H, W] → [B, T, Cout, H', W'].
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv(x, 0, None)
    }
}

impl Resumable for CausalConv3d {
    /// A kernel with `kt > 1` taps: the last `kt − 1` input frames carry over (spec §8).
    fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        cache.step(x, self.taps.dim(0)? - 1, |x, first| self.conv(x, first, None))
    }
}

/// `CausalConv3d(C, C, (3,1,1), stride=(2,1,1), padding=0)`: the `time_conv` of `downsample3d`
/// under the all-at-once rule of spec §4.3 on `y₀ … y_{T−1}` (T odd): output frame 0 is `y₀`
/// unchanged, output frame `k ≥ 1` is the conv of `(y_{2k−2}, y_{2k−1}, y_{2k})`.
///
/// The windows are gathered on the channel axis (tap-major) and run as one matmul.
#[derive(Clone, Debug)]
pub struct TimeDownConv {
    /// `[C, 3, C]`: read as `[C, 3·C]`, column `τ·C + c` is `weight[:, c, τ]`.
    weight: Tensor,
    bias: Tensor,
}

impl TimeDownConv {
    /// Weight `[c, c, 3, 1, 1]` and bias `[c]` under `vb`.
    pub fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        let w = vb.get((c, c, 3, 1, 1), "weight")?;
        let weight = rearranged(&w, w.squeeze(4)?.squeeze(3)?.permute((0, 2, 1))?)?;
        let bias = vb.get(c, "bias")?.reshape((c, 1))?;
        Ok(Self { weight, bias })
    }
}

impl Module for TimeDownConv {
    /// `y` [B, T, C, H, W] with T odd → [B, 1 + (T−1)/2, C, H, W].
    fn forward(&self, y: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = y.dims5()?;
        if t.is_multiple_of(2) {
            candle_core::bail!("downsample3d time_conv: {t} frames, needs an odd count (video of 1 + 4k frames)")
        }
        let k = (t - 1) / 2;
        if k == 0 {
            return Ok(y.clone());
        }
        let y = y.reshape((b, t, c, h * w))?;
        // frames (2k−2, 2k−1) side by side, then frame 2k: windows [B, K, 3C, HW]
        let pairs = y.narrow(1, 0, 2 * k)?.reshape((b, k, 2 * c, h * w))?;
        let ends = y.narrow(1, 1, 2 * k)?.reshape((b, k, 2, c, h * w))?.narrow(2, 1, 1)?.squeeze(2)?;
        let windows = Tensor::cat(&[pairs, ends], 2)?.reshape((b * k, 3 * c, h * w))?;
        let weight = self.weight.reshape((1, c, 3 * c))?.broadcast_as((b * k, c, 3 * c))?;
        let out = weight.matmul(&windows)?.broadcast_add(&self.bias)?.reshape((b, k, c, h, w))?;
        Tensor::cat(&[y.narrow(1, 0, 1)?.reshape((b, 1, c, h, w))?, out], 1)
    }
}

impl Resumable for TimeDownConv {
    /// The last input frame carries over: after it (an even-indexed frame `y_{2k}`), the next
    /// frames pair up as `(y_{2k}, y_{2k+1}, y_{2k+2})`, … (spec §8).
    fn forward_cached(&self, y: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        cache.step(y, 1, |y, first| {
            let out = self.forward(y)?;
            out.narrow(1, first, out.dim(1)? - first)
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{DType, Device, IndexOp, D};
    use std::collections::HashMap;

    /// Largest |a − b| in f32.
    pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a.to_dtype(DType::F32).unwrap() - b.to_dtype(DType::F32).unwrap()).unwrap();
        d.abs().unwrap().flatten_all().unwrap().max(D::Minus1).unwrap().to_scalar::<f32>().unwrap()
    }

    /// Deterministic pseudo-random values in [−1, 1) (no dependency on candle's RNG).
    pub(crate) fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    pub(crate) fn tensor(shape: &[usize], seed: u64) -> Tensor {
        Tensor::from_vec(values(shape.iter().product(), seed), shape, &Device::Cpu).unwrap()
    }

    pub(crate) fn vb_of(tensors: Vec<(&str, Tensor)>) -> VarBuilder<'static> {
        let map: HashMap<String, Tensor> = tensors.into_iter().map(|(k, v)| (k.to_string(), v)).collect();
        VarBuilder::from_tensors(map, DType::F32, &Device::Cpu)
    }

    /// Direct triple loop (time, then each output position and channel) of a causal conv3d on
    /// the official layout [Cin, T, H, W] (B = 1): front pad `2·pt` frames, symmetric spatial pad.
    fn reference_conv3d(
        x: &[f32],
        (cin, t, h, w): (usize, usize, usize, usize),
        wt: &[f32],
        bias: &[f32],
        cout: usize,
        (kt, k): (usize, usize),
        p: usize,
    ) -> Vec<f32> {
        let front = kt - 1;
        let (ho, wo) = (h + 2 * p - k + 1, w + 2 * p - k + 1);
        let mut y = vec![0f32; cout * t * ho * wo];
        for o in 0..cout {
            for ti in 0..t {
                for i in 0..ho {
                    for j in 0..wo {
                        let mut acc = bias[o] as f64;
                        for c in 0..cin {
                            for tau in 0..kt {
                                let src_t = ti as isize + tau as isize - front as isize;
                                if src_t < 0 {
                                    continue;
                                }
                                for a in 0..k {
                                    for bb in 0..k {
                                        let (si, sj) = (
                                            i as isize + a as isize - p as isize,
                                            j as isize + bb as isize - p as isize,
                                        );
                                        if si < 0 || sj < 0 || si >= h as isize || sj >= w as isize {
                                            continue;
                                        }
                                        let xv = x[((c * t + src_t as usize) * h + si as usize) * w + sj as usize];
                                        let wv = wt[(((o * cin + c) * kt + tau) * k + a) * k + bb];
                                        acc += (xv * wv) as f64;
                                    }
                                }
                            }
                        }
                        y[((o * t + ti) * ho + i) * wo + j] = acc as f32;
                    }
                }
            }
        }
        y
    }

    #[test]
    fn causal_conv3d_matches_a_direct_loop() {
        for (cin, cout, kt, k, p, t, h, w) in [
            (3, 4, 3, 3, 1, 5, 4, 6),
            (2, 3, 3, 3, 1, 1, 3, 3),
            (2, 3, 3, 3, 1, 2, 3, 4),
            (3, 2, 1, 1, 0, 4, 3, 2),
            (4, 6, 3, 1, 0, 3, 2, 3),
        ] {
            let wt = tensor(&[cout, cin, kt, k, k], 1 + t as u64);
            let bias = tensor(&[cout], 7);
            let x = tensor(&[1, cin, t, h, w], 3 + cin as u64); // official layout
            let conv =
                CausalConv3d::new(cin, cout, kt, k, p, vb_of(vec![("weight", wt.clone()), ("bias", bias.clone())]))
                    .unwrap();
            let y = conv.forward(&x.permute((0, 2, 1, 3, 4)).unwrap().contiguous().unwrap()).unwrap();
            let y = y.permute((0, 2, 1, 3, 4)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let r = reference_conv3d(&flat(&x), (cin, t, h, w), &flat(&wt), &flat(&bias), cout, (kt, k), p);
            let err = y.iter().zip(&r).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(err < 1e-5, "cin {cin} cout {cout} kt {kt} k {k} t {t}: max err {err}");
        }
    }

    #[test]
    fn time_down_conv_follows_the_frame_rule() {
        let (c, t, h, w) = (3, 7, 2, 2);
        let wt = tensor(&[c, c, 3, 1, 1], 11);
        let bias = tensor(&[c], 12);
        let y = tensor(&[1, t, c, h, w], 13);
        let conv = TimeDownConv::new(c, vb_of(vec![("weight", wt.clone()), ("bias", bias.clone())])).unwrap();
        let out = conv.forward(&y).unwrap();
        assert_eq!(out.dims(), &[1, 4, c, h, w]);
        assert!(max_abs_diff(&out.i((.., 0)).unwrap(), &y.i((.., 0)).unwrap()) == 0.0);
        let (wv, bv) = (wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(), bias.to_vec1::<f32>().unwrap());
        for kk in 1..4 {
            for o in 0..c {
                for pos in 0..h * w {
                    let mut acc = bv[o];
                    for tau in 0..3 {
                        let frame =
                            y.i((0, 2 * kk - 2 + tau)).unwrap().reshape((c, h * w)).unwrap().to_vec2::<f32>().unwrap();
                        for ci in 0..c {
                            acc += wv[(o * c + ci) * 3 + tau] * frame[ci][pos];
                        }
                    }
                    let got = out.i((0, kk, o)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()[pos];
                    assert!((got - acc).abs() < 1e-5, "frame {kk} channel {o}: {got} vs {acc}");
                }
            }
        }
        assert!(conv.forward(&y.narrow(1, 0, 4).unwrap()).is_err(), "even frame counts are rejected");
    }
}
