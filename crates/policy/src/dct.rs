//! The block-DCT pixel code: the encoder of the models trained on the reacher task
//! (`crates/sim`), standing in for the Wan VAE.
//!
//! An image's latent is a fixed linear code, JPEG-like: the image (values in [0, 1]) is scaled to
//! [−1, 1] (`2v − 1`), cut into `f×f` blocks, and each block of each colour keeps its
//! orthonormal 2-D DCT-II coefficients of the low frequencies `(u, v)`, `u + v ≤ order`
//! (ordered by `u + v`, then `u` descending). Channel `c·terms + j` of latent position
//! `(by, bx)` holds term `j` of colour `c` of block `(by, bx)`, standardised per channel with
//! the training images' statistics ([`LatentStats`], as Cosmos standardises Wan latents).
//! Decoding is the transpose (the projection onto the kept frequencies), clamped to [0, 1].
//!
//! [`DctCodec`] also lays the codes out in a Cosmos sample buffer `[C, T, H, W]` (row-major,
//! channel slowest): blank frames hold the code of a black image, vectors (proprio, actions) are
//! tiled over a frame (spec §6 `flat[i] = v[i mod n]`), so that training targets and the
//! inference condition are built by the same code.
//!
//! The video models of the reacher (Fast-WAM-IDM, Motus) code their two cameras side by side,
//! `[primary | wrist]` along the latent width ([`ROW_CAMERAS`]): an observation's latent frame
//! and ψ's predicted images are [`DctImageCode::observation_latent`] and
//! [`DctImageCode::forecast`].

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use wamachine_cosmos::{Config, Layout};
use wamachine_stateful::{ModelResult, Observation};

use crate::error::{model_err, PolicyError, Result};
use crate::image::Image;

/// The cameras of the side-by-side latent, left to right.
pub const ROW_CAMERAS: [&str; 2] = ["primary", "wrist"];

/// Per-channel mean and standard deviation of the DCT coefficients.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatentStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl LatentStats {
    /// Mean 0, std 1 (raw coefficients).
    pub fn identity(channels: usize) -> Self {
        Self { mean: vec![0.0; channels], std: vec![1.0; channels] }
    }

    /// Statistics of the raw coefficients of `images` (std floored at 1e-3).
    pub fn fit<'a>(
        block: usize,
        max_order: usize,
        image_size: usize,
        images: impl IntoIterator<Item = &'a Image>,
    ) -> Self {
        let raw = DctCode::new(block, max_order, image_size);
        let c = 3 * raw.terms;
        let (mut sum, mut sq, mut n) = (vec![0f64; c], vec![0f64; c], 0usize);
        let plane = raw.side * raw.side;
        for img in images {
            let code = raw.encode(img);
            for k in 0..c {
                for v in &code[k * plane..(k + 1) * plane] {
                    sum[k] += *v as f64;
                    sq[k] += (*v as f64).powi(2);
                }
            }
            n += plane;
        }
        let n = n.max(1) as f64;
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std =
            sq.iter().zip(&sum).map(|(q, s)| ((q / n - (s / n).powi(2)).max(0.0).sqrt().max(1e-3)) as f32).collect();
        Self { mean, std }
    }
}

/// DCT terms kept per colour channel: `(u, v)` with `u + v ≤ max_order`.
pub fn dct_terms(max_order: usize) -> usize {
    let k = max_order + 1;
    k * (k + 1) / 2
}

/// The raw block-DCT code of an image (no standardisation).
#[derive(Clone, Debug)]
struct DctCode {
    block: usize,
    side: usize,
    image_size: usize,
    terms: usize,
    /// `terms × f × f` basis images.
    basis: Vec<f32>,
}

impl DctCode {
    fn new(block: usize, max_order: usize, image_size: usize) -> Self {
        let f = block;
        let mut freqs = Vec::new();
        for order in 0..=max_order {
            for u in (0..=order).rev() {
                freqs.push((u, order - u));
            }
        }
        let alpha = |k: usize| if k == 0 { (1.0 / f as f64).sqrt() } else { (2.0 / f as f64).sqrt() };
        let mut basis = Vec::with_capacity(freqs.len() * f * f);
        for &(u, v) in &freqs {
            for y in 0..f {
                for x in 0..f {
                    let cy = ((2 * y + 1) as f64 * u as f64 * std::f64::consts::PI / (2 * f) as f64).cos();
                    let cx = ((2 * x + 1) as f64 * v as f64 * std::f64::consts::PI / (2 * f) as f64).cos();
                    basis.push((alpha(u) * alpha(v) * cy * cx) as f32);
                }
            }
        }
        Self { block: f, side: image_size / f, image_size, terms: freqs.len(), basis }
    }

    /// `[3·terms, side, side]` coefficients of `2·image − 1`.
    fn encode(&self, image: &Image) -> Vec<f32> {
        let (f, side, terms) = (self.block, self.side, self.terms);
        let mut out = vec![0f32; 3 * terms * side * side];
        for c in 0..3 {
            for by in 0..side {
                for bx in 0..side {
                    for j in 0..terms {
                        let b = &self.basis[j * f * f..(j + 1) * f * f];
                        let mut acc = 0f32;
                        for y in 0..f {
                            for x in 0..f {
                                acc += (2.0 * image.at(by * f + y, bx * f + x, c) - 1.0) * b[y * f + x];
                            }
                        }
                        out[((c * terms + j) * side + by) * side + bx] = acc;
                    }
                }
            }
        }
        out
    }

    /// The `[S, S, 3]` image of `[3·terms, side, side]` coefficients, clamped to [0, 1] if `clamp`.
    fn decode(&self, code: &[f32], clamp: bool) -> Image {
        let (f, side, terms, s) = (self.block, self.side, self.terms, self.image_size);
        let mut chw = vec![0f32; 3 * s * s];
        for c in 0..3 {
            for by in 0..side {
                for bx in 0..side {
                    for j in 0..terms {
                        let a = code[((c * terms + j) * side + by) * side + bx];
                        let b = &self.basis[j * f * f..(j + 1) * f * f];
                        for y in 0..f {
                            for x in 0..f {
                                chw[(c * s + by * f + y) * s + bx * f + x] += a * b[y * f + x];
                            }
                        }
                    }
                }
            }
        }
        for v in &mut chw {
            *v = (*v + 1.0) * 0.5;
            if clamp {
                *v = v.clamp(0.0, 1.0);
            }
        }
        let hwc = (0..s * s * 3).map(|i| chw[(i % 3) * s * s + i / 3]).collect();
        Image::new(s, s, 3, hwc).expect("S·S·3 values")
    }
}

/// Images ↔ standardised latent frames: the block-DCT code of `image_size²` frames with its
/// per-channel statistics, independent of any model's sample layout.
#[derive(Clone, Debug)]
pub struct DctImageCode {
    dct: DctCode,
    stats: LatentStats,
}

impl DctImageCode {
    /// The code of `block × block` pixel blocks, DCT orders up to `max_order`, for
    /// `image_size²` frames, standardised with `stats` (one mean / std per latent channel).
    pub fn new(block: usize, max_order: usize, image_size: usize, stats: LatentStats) -> Result<Self> {
        if block == 0 || !image_size.is_multiple_of(block) {
            return Err(PolicyError::Usage(format!("dct: {block}×{block} blocks do not tile a {image_size}² image")));
        }
        if max_order > 2 * (block - 1) || dct_terms(max_order) > block * block {
            return Err(PolicyError::Usage(format!("dct: order {max_order} does not fit a {block}×{block} block")));
        }
        let dct = DctCode::new(block, max_order, image_size);
        let c = 3 * dct.terms;
        if stats.mean.len() != c || stats.std.len() != c {
            return Err(PolicyError::Usage(format!(
                "dct: {c} latent channels, but {} / {} statistics",
                stats.mean.len(),
                stats.std.len()
            )));
        }
        Ok(Self { dct, stats })
    }

    pub fn stats(&self) -> &LatentStats {
        &self.stats
    }

    /// Side of the square frames it codes.
    pub fn image_size(&self) -> usize {
        self.dct.image_size
    }

    /// Latent channels C = 3 colours × kept terms.
    pub fn channels(&self) -> usize {
        3 * self.dct.terms
    }

    /// Side of a frame's latent grid, `image_size / block`.
    pub fn latent_side(&self) -> usize {
        self.dct.side
    }

    /// The standardised latent frame `[C, H, W]` of an image.
    pub fn encode_image(&self, image: &Image) -> Vec<f32> {
        let mut code = self.dct.encode(image);
        let plane = self.dct.side * self.dct.side;
        for (k, chunk) in code.chunks_mut(plane).enumerate() {
            for v in chunk {
                *v = (*v - self.stats.mean[k]) / self.stats.std[k];
            }
        }
        code
    }

    /// The image (in [0, 1]) of a standardised latent frame `[C, H, W]`.
    pub fn decode_image(&self, frame: &[f32]) -> Image {
        let plane = self.dct.side * self.dct.side;
        let raw: Vec<f32> =
            frame.iter().enumerate().map(|(i, v)| v * self.stats.std[i / plane] + self.stats.mean[i / plane]).collect();
        self.dct.decode(&raw, true)
    }

    /// The latent `[C, H, n·W]` of `n` images side by side (`[image_0 | image_1 | …]`): the code
    /// of their horizontal concatenation, since the blocks are coded independently.
    pub fn encode_row(&self, images: &[&Image]) -> Vec<f32> {
        let codes: Vec<Vec<f32>> = images.iter().map(|im| self.encode_image(im)).collect();
        let side = self.dct.side;
        let mut out = Vec::with_capacity(codes.len() * codes.first().map_or(0, Vec::len));
        for row in 0..self.channels() * side {
            for code in &codes {
                out.extend_from_slice(&code[row * side..(row + 1) * side]);
            }
        }
        out
    }

    /// The `n` images of a side-by-side latent `[C, H, n·W]` ([`DctImageCode::encode_row`]).
    pub fn decode_row(&self, latent: &[f32], n: usize) -> Result<Vec<Image>> {
        let side = self.dct.side;
        if n == 0 || latent.len() != n * self.channels() * side * side {
            return Err(PolicyError::Usage(format!(
                "dct: a row of {n} frames has {} latent values, not {}",
                n * self.channels() * side * side,
                latent.len()
            )));
        }
        Ok((0..n)
            .map(|k| {
                let frame: Vec<f32> =
                    latent.chunks(n * side).flat_map(|row| row[k * side..(k + 1) * side].iter().copied()).collect();
                self.decode_image(&frame)
            })
            .collect())
    }

    /// The latent frame `[1, C, 1, side, 2·side]` of an observation's [`ROW_CAMERAS`] images
    /// (`[3, S, S]` in [0, 1]), on the device of its `state`.
    pub fn observation_latent(&self, observation: &Observation) -> ModelResult<Tensor> {
        let image = |name: &str| Image::from_chw(observation.get(name)?).map_err(model_err);
        let row = self.encode_row(&[&image(ROW_CAMERAS[0])?, &image(ROW_CAMERAS[1])?]);
        let side = self.latent_side();
        Ok(Tensor::from_vec(row, (1, self.channels(), 1, side, 2 * side), observation.get("state")?.device())?)
    }

    /// ψ of a predicted latent frame `[1, C, 1, side, 2·side]`: the frame as the predicted
    /// `latent`, its halves decoded to the [`ROW_CAMERAS`] images; the state is `current`'s.
    pub fn forecast(&self, frame: &Tensor, current: &Observation) -> ModelResult<Observation> {
        let device = frame.device().clone();
        let images = self.decode_row(&frame.flatten_all()?.to_vec1::<f32>()?, ROW_CAMERAS.len()).map_err(model_err)?;
        let chw = |im: &Image| im.to_chw(&device).map_err(model_err);
        Ok(Observation::new(current.index + 1)
            .with("latent", frame.contiguous()?)
            .with(ROW_CAMERAS[0], chw(&images[0])?)
            .with(ROW_CAMERAS[1], chw(&images[1])?)
            .with("state", current.get("state")?.clone()))
    }
}

/// Images ↔ latent frames of one Cosmos config, and the sample-buffer layout.
#[derive(Clone, Debug)]
pub struct DctCodec {
    layout: Layout,
    channels: usize,
    code: DctImageCode,
}

impl DctCodec {
    /// The code of `block × block` pixel blocks, DCT orders up to `max_order`, for
    /// `image_size²` frames and the latent layout of `cfg`.
    pub fn new(cfg: &Config, block: usize, max_order: usize, image_size: usize, stats: LatentStats) -> Result<Self> {
        let dct = DctCode::new(block, max_order, image_size);
        let l = &cfg.layout;
        if block == 0 || !image_size.is_multiple_of(block) || (dct.side, dct.side) != (l.latent_height, l.latent_width)
        {
            return Err(PolicyError::Usage(format!(
                "dct: {block}×{block} blocks of a {image_size}² image do not give the {}×{} latent grid",
                l.latent_height, l.latent_width
            )));
        }
        if 3 * dct.terms != cfg.in_channels || stats.mean.len() != cfg.in_channels || stats.std.len() != cfg.in_channels
        {
            return Err(PolicyError::Usage(format!(
                "dct: {} terms × 3 colours, {} / {} statistics, but the DiT has {} latent channels",
                dct.terms,
                stats.mean.len(),
                stats.std.len(),
                cfg.in_channels
            )));
        }
        let code = DctImageCode::new(block, max_order, image_size, stats)?;
        Ok(Self { layout: cfg.layout.clone(), channels: cfg.in_channels, code })
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    pub fn stats(&self) -> &LatentStats {
        self.code.stats()
    }

    /// Side of the square frames it codes.
    pub fn image_size(&self) -> usize {
        self.code.image_size()
    }

    /// Values of one latent frame (C·H·W).
    pub fn frame_len(&self) -> usize {
        self.channels * self.layout.latent_height * self.layout.latent_width
    }

    /// Values of one sample (C·T·H·W).
    pub fn sample_len(&self) -> usize {
        self.frame_len() * self.layout.latent_frames
    }

    /// `(B, C, T, H, W)`.
    pub fn shape(&self, batch: usize) -> (usize, usize, usize, usize, usize) {
        (batch, self.channels, self.layout.latent_frames, self.layout.latent_height, self.layout.latent_width)
    }

    fn at(&self, k: usize, t: usize, y: usize, x: usize) -> usize {
        let (h, w) = (self.layout.latent_height, self.layout.latent_width);
        ((k * self.layout.latent_frames + t) * h + y) * w + x
    }

    /// The standardised latent frame `[C, H, W]` of an image.
    pub fn encode_image(&self, image: &Image) -> Vec<f32> {
        self.code.encode_image(image)
    }

    /// The image (in [0, 1]) of a standardised latent frame `[C, H, W]`.
    pub fn decode_image(&self, frame: &[f32]) -> Image {
        self.code.decode_image(frame)
    }

    /// Latent frame `t` `[C, H, W]` of a sample buffer.
    pub fn frame(&self, buf: &[f32], t: usize) -> Vec<f32> {
        let (h, w) = (self.layout.latent_height, self.layout.latent_width);
        let mut out = Vec::with_capacity(self.frame_len());
        for k in 0..self.channels {
            let start = self.at(k, t, 0, 0);
            out.extend_from_slice(&buf[start..start + h * w]);
        }
        out
    }

    /// Writes latent frame `frame` `[C, H, W]` into frame `t` of a sample buffer.
    pub fn put_frame(&self, buf: &mut [f32], t: usize, frame: &[f32]) {
        let hw = self.layout.latent_height * self.layout.latent_width;
        for k in 0..self.channels {
            let start = self.at(k, t, 0, 0);
            buf[start..start + hw].copy_from_slice(&frame[k * hw..(k + 1) * hw]);
        }
    }

    /// Writes the code of `image` into frame `t` of a sample buffer.
    pub fn put_image(&self, buf: &mut [f32], t: usize, image: &Image) {
        let code = self.encode_image(image);
        self.put_frame(buf, t, &code);
    }

    /// The image held by frame `t` of a sample buffer.
    pub fn get_image(&self, buf: &[f32], t: usize) -> Image {
        self.decode_image(&self.frame(buf, t))
    }

    /// Tiles `v` over frame `t` (spec §6 injection).
    pub fn put_vector(&self, buf: &mut [f32], t: usize, v: &[f32]) {
        let (h, w) = (self.layout.latent_height, self.layout.latent_width);
        for k in 0..self.channels {
            for y in 0..h {
                for x in 0..w {
                    let i = (k * h + y) * w + x;
                    buf[self.at(k, t, y, x)] = v[i % v.len()];
                }
            }
        }
    }

    /// Frame `t` filled with the code of a black image.
    pub fn put_blank(&self, buf: &mut [f32], t: usize) {
        let s = self.image_size();
        let blank = self.encode_image(&Image::filled(s, s, 3, 0.0));
        self.put_frame(buf, t, &blank);
    }

    /// A sample buffer whose conditioning frames hold `proprio` and the latent frames of the
    /// wrist and primary cameras (`[C, H, W]` each), blank elsewhere; generated frames are 0.
    pub fn conditioning(&self, proprio: &[f32], wrist: &[f32], primary: &[f32]) -> Vec<f32> {
        let l = &self.layout;
        let mut buf = vec![0f32; self.sample_len()];
        for t in 0..l.conditioning_frames {
            self.put_blank(&mut buf, t);
        }
        if let Some(t) = l.proprio_frame {
            self.put_vector(&mut buf, t, proprio);
        }
        if let Some(t) = l.wrist_frame {
            self.put_frame(&mut buf, t, wrist);
        }
        if let Some(t) = l.primary_frame {
            self.put_frame(&mut buf, t, primary);
        }
        buf
    }

    /// The `[1, C, T_c, H, W]` conditioning latents of a sample buffer.
    pub fn conditioning_latents(&self, buf: Vec<f32>, device: &Device) -> candle_core::Result<Tensor> {
        let tc = self.layout.conditioning_frames;
        Tensor::from_vec(buf, self.shape(1), device)?.narrow(2, 0, tc)?.contiguous()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(seed: usize) -> Image {
        let s = 16;
        let data = (0..s * s * 3).map(|i| (((i * 37 + seed * 11) % 97) as f32) / 96.0).collect();
        Image::new(s, s, 3, data).unwrap()
    }

    fn cfg(max_order: usize) -> Config {
        let mut cfg = Config::libero_2b();
        cfg.layout.latent_height = 2;
        cfg.layout.latent_width = 2;
        cfg.in_channels = 3 * dct_terms(max_order);
        cfg
    }

    #[test]
    fn the_code_is_an_orthonormal_projection() {
        let images: Vec<Image> = (0..4).map(image).collect();
        let stats = LatentStats::fit(8, 2, 16, &images);
        let codec = DctCodec::new(&cfg(2), 8, 2, 16, stats).unwrap();
        let dct = &codec.code.dct;
        let n = 64;
        for i in 0..dct.terms {
            for j in 0..dct.terms {
                let d: f32 = (0..n).map(|k| dct.basis[i * n + k] * dct.basis[j * n + k]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5, "<b{i}, b{j}> = {d}");
            }
        }
        for img in &images {
            let raw = dct.encode(img);
            // coding the (unclamped) decoded image again gives the same code
            let again = dct.encode(&dct.decode(&raw, false));
            let drift = raw.iter().zip(&again).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(drift < 1e-4, "re-coding drift {drift}");
            // standardisation is undone exactly
            let back = codec.decode_image(&codec.encode_image(img));
            let want = dct.decode(&raw, true);
            let err = back.data().iter().zip(want.data()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(err < 1e-5, "{err}");
        }
    }

    #[test]
    fn a_row_of_frames_is_their_codes_side_by_side() {
        let images: Vec<Image> = (0..2).map(image).collect();
        let code = DctImageCode::new(8, 2, 16, LatentStats::fit(8, 2, 16, &images)).unwrap();
        let row = code.encode_row(&[&images[0], &images[1]]);
        // [C, 2, 4]: columns 0..2 from the first image, 2..4 from the second
        let (a, b) = (code.encode_image(&images[0]), code.encode_image(&images[1]));
        for r in 0..code.channels() * 2 {
            assert_eq!(&row[r * 4..r * 4 + 2], &a[r * 2..r * 2 + 2]);
            assert_eq!(&row[r * 4 + 2..r * 4 + 4], &b[r * 2..r * 2 + 2]);
        }
        let back = code.decode_row(&row, 2).unwrap();
        assert_eq!(back[0].data(), code.decode_image(&a).data());
        assert_eq!(back[1].data(), code.decode_image(&b).data());
        assert!(code.decode_row(&row, 3).is_err());
        assert!(DctImageCode::new(8, 2, 12, LatentStats::identity(18)).is_err(), "blocks do not tile");
        assert!(DctImageCode::new(8, 2, 16, LatentStats::identity(9)).is_err(), "statistics mismatch");
    }

    #[test]
    fn a_constant_image_is_its_dc_term() {
        // 2v − 1 = 0.5 over an 8×8 block: DC = 0.5 · 8 (orthonormal), every other term 0
        let codec = DctCodec::new(&cfg(1), 8, 1, 16, LatentStats::identity(9)).unwrap();
        let code = codec.encode_image(&Image::filled(16, 16, 3, 0.75));
        let plane = 4;
        for (k, v) in code.iter().enumerate() {
            let want = if (k / plane) % 3 == 0 { 4.0 } else { 0.0 };
            assert!((v - want).abs() < 1e-5, "coefficient {k}: {v}");
        }
    }

    #[test]
    fn vectors_and_frames_land_in_their_slots() {
        let codec = DctCodec::new(&cfg(2), 8, 2, 16, LatentStats::identity(18)).unwrap();
        let l = codec.layout().clone();
        let wrist = codec.encode_image(&image(1));
        let primary = codec.encode_image(&image(2));
        let buf = codec.conditioning(&[0.25, -0.5], &wrist, &primary);
        assert_eq!(codec.frame(&buf, l.wrist_frame.unwrap()), wrist);
        assert_eq!(codec.frame(&buf, l.primary_frame.unwrap()), primary);
        let p = codec.frame(&buf, l.proprio_frame.unwrap());
        assert!(p.iter().enumerate().all(|(i, v)| *v == [0.25, -0.5][i % 2]));
        assert!(codec.frame(&buf, l.action_frame).iter().all(|&v| v == 0.0));
        let latents = codec.conditioning_latents(buf, &Device::Cpu).unwrap();
        assert_eq!(latents.dims(), [1, 18, l.conditioning_frames, 2, 2]);
        assert!(DctCodec::new(&cfg(2), 8, 1, 16, LatentStats::identity(9)).is_err(), "channel mismatch");
    }
}
