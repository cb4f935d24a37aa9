//! Observations ↔ the tiny model's latents.
//!
//! There is no VAE. An image's latent is a fixed linear code, JPEG-like: the image is scaled
//! to [−1, 1] (`2v − 1`), cut into `f×f` blocks, and each block of each colour keeps its
//! orthonormal 2-D DCT-II coefficients of the low frequencies `(u, v)`, `u + v ≤ order`
//! (ordered by `u + v`, then `u` descending). Channel `c·terms + j` of latent position
//! `(by, bx)` holds term `j` of colour `c` of block `(by, bx)`, standardised per channel with
//! the training images' statistics ([`LatentStats`], as Cosmos standardises Wan latents).
//! Decoding is the transpose (the projection onto the kept frequencies). The vectors (proprio,
//! action chunk, value) are injected by the Cosmos tiling (spec §6: `flat[i] = v[i mod n]`
//! over the (C, H, W)-flattened frame) and read back by averaging
//! ([`wamachine_cosmos::Layout::read_actions`] and friends). Blank frames hold the code of a
//! black image. Sample buffers are `[C, T, H, W]` row-major, channel slowest.

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};
use wamachine_cosmos::{Config, Layout};

use crate::demo::Sample;
use crate::render::Image;
use crate::tiny::spec::TinySpec;
use crate::world::{Action, Observation, ACTION_DIM};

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

    /// Statistics of the raw coefficients over `images` (std floored at 1e-3).
    pub fn fit<'a>(spec: &TinySpec, image_size: usize, images: impl IntoIterator<Item = &'a Image>) -> Self {
        let raw = DctCode::new(spec, image_size);
        let c = spec.latent_channels();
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
    fn new(spec: &TinySpec, image_size: usize) -> Self {
        let f = spec.block;
        let mut freqs = Vec::new();
        for order in 0..=spec.dct_max_order {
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
                                acc += (2.0 * image.pixel(c, by * f + y, bx * f + x) - 1.0) * b[y * f + x];
                            }
                        }
                        out[((c * terms + j) * side + by) * side + bx] = acc;
                    }
                }
            }
        }
        out
    }

    /// The image of `[3·terms, side, side]` coefficients, clamped to [0, 1] if `clamp`.
    fn decode(&self, code: &[f32], clamp: bool) -> Image {
        let (f, side, terms, s) = (self.block, self.side, self.terms, self.image_size);
        let mut data = vec![0f32; 3 * s * s];
        for c in 0..3 {
            for by in 0..side {
                for bx in 0..side {
                    for j in 0..terms {
                        let a = code[((c * terms + j) * side + by) * side + bx];
                        let b = &self.basis[j * f * f..(j + 1) * f * f];
                        for y in 0..f {
                            for x in 0..f {
                                data[(c * s + by * f + y) * s + bx * f + x] += a * b[y * f + x];
                            }
                        }
                    }
                }
            }
        }
        for v in &mut data {
            *v = (*v + 1.0) * 0.5;
            if clamp {
                *v = v.clamp(0.0, 1.0);
            }
        }
        Image::from_chw(s, data).expect("3·S·S values")
    }
}

/// Encoder / decoder between task observations and latent frames of one config.
#[derive(Clone, Debug)]
pub struct LatentCodec {
    layout: Layout,
    channels: usize,
    dct: DctCode,
    stats: LatentStats,
}

impl LatentCodec {
    pub fn new(cfg: &Config, spec: &TinySpec, image_size: usize, stats: LatentStats) -> Self {
        Self { layout: cfg.layout.clone(), channels: cfg.in_channels, dct: DctCode::new(spec, image_size), stats }
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    pub fn stats(&self) -> &LatentStats {
        &self.stats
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
        let mut code = self.dct.encode(image);
        let plane = self.dct.side * self.dct.side;
        for (k, chunk) in code.chunks_mut(plane).enumerate() {
            for v in chunk {
                *v = (*v - self.stats.mean[k]) / self.stats.std[k];
            }
        }
        code
    }

    /// The image of a standardised latent frame `[C, H, W]`.
    pub fn decode_image(&self, frame: &[f32]) -> Image {
        let plane = self.dct.side * self.dct.side;
        let raw: Vec<f32> =
            frame.iter().enumerate().map(|(i, v)| v * self.stats.std[i / plane] + self.stats.mean[i / plane]).collect();
        self.dct.decode(&raw, true)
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

    fn put_frame(&self, buf: &mut [f32], t: usize, frame: &[f32]) {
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

    fn blank(&self) -> Vec<f32> {
        self.encode_image(&Image::filled(self.dct.image_size, [0.0; 3]))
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

    fn fill(&self, buf: &mut [f32], t: usize, value: f32) {
        self.put_vector(buf, t, &[value]);
    }

    fn put_blank(&self, buf: &mut [f32], t: usize) {
        let blank = self.blank();
        self.put_frame(buf, t, &blank);
    }

    /// The conditioning frames of an observation; generated frames are left at 0.
    pub fn condition(&self, obs: &Observation) -> Vec<f32> {
        let mut buf = vec![0f32; self.sample_len()];
        self.write_condition(&mut buf, obs);
        buf
    }

    /// The conditioning frames of a *predicted* observation given as latents: the future
    /// proprio and the generated future wrist / primary frames (`[C, H, W]` each).
    pub fn condition_from_frames(&self, proprio: &[f32], wrist: &[f32], primary: &[f32]) -> Vec<f32> {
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

    fn write_condition(&self, buf: &mut [f32], obs: &Observation) {
        let l = &self.layout;
        for t in 0..l.conditioning_frames {
            self.put_blank(buf, t);
        }
        if let Some(t) = l.proprio_frame {
            self.put_vector(buf, t, &obs.proprio);
        }
        if let Some(t) = l.wrist_frame {
            self.put_image(buf, t, &obs.wrist);
        }
        if let Some(t) = l.primary_frame {
            self.put_image(buf, t, &obs.image);
        }
    }

    /// The clean training latent x0 of a demonstration sample: its conditioning frames and
    /// the targets of every generated frame (actions, future proprio, future images, value
    /// mapped to [−1, 1] by `2v − 1`).
    pub fn training_target(&self, sample: &Sample) -> Vec<f32> {
        let l = &self.layout;
        let mut buf = vec![0f32; self.sample_len()];
        self.write_condition(&mut buf, &sample.observation);
        for t in l.conditioning_frames..l.latent_frames {
            self.put_blank(&mut buf, t);
        }
        let actions: Vec<f32> = sample.actions.iter().flatten().copied().collect();
        self.put_vector(&mut buf, l.action_frame, &actions);
        if let Some(t) = l.future_proprio_frame {
            self.put_vector(&mut buf, t, &sample.future.proprio);
        }
        if let Some(t) = l.future_wrist_frame {
            self.put_image(&mut buf, t, &sample.future.wrist);
        }
        if let Some(t) = l.future_primary_frame {
            self.put_image(&mut buf, t, &sample.future.image);
        }
        if let Some(t) = l.value_frame {
            self.fill(&mut buf, t, 2.0 * sample.value - 1.0);
        }
        buf
    }

    /// A batch `[B, C, T, H, W]` from sample buffers.
    pub fn batch(&self, buffers: &[&[f32]], device: &Device) -> Result<Tensor> {
        let mut all = Vec::with_capacity(buffers.len() * self.sample_len());
        for b in buffers {
            all.extend_from_slice(b);
        }
        Tensor::from_vec(all, self.shape(buffers.len()), device)
    }

    /// The action chunk of a final sample `[1, C, T, H, W]`, clipped to [−1, 1].
    pub fn actions(&self, sample: &Tensor) -> Result<Vec<Action>> {
        let a = self.layout.read_actions(sample)?.flatten_all()?.to_vec1::<f32>()?;
        Ok(a.chunks(ACTION_DIM).map(|c| [c[0].clamp(-1.0, 1.0), c[1].clamp(-1.0, 1.0)]).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{demonstrate, DemoConfig};
    use crate::tiny::TinySpec;
    use crate::{EpisodeSpec, Expert, Split, TaskConfig};

    fn setup() -> (TaskConfig, TinySpec, Config, Vec<Sample>) {
        let task = TaskConfig::reacher();
        let spec = TinySpec::shipped();
        let cfg = spec.cosmos_config(&task);
        let (samples, _) =
            demonstrate(&task, &DemoConfig::default(), EpisodeSpec::of(Split::Train, 1), &mut Expert::default())
                .unwrap();
        (task, spec, cfg, samples)
    }

    #[test]
    fn dct_code_is_an_orthonormal_projection() {
        let (task, spec, cfg, samples) = setup();
        let images: Vec<&Image> = samples.iter().flat_map(|s| [&s.observation.image, &s.observation.wrist]).collect();
        let stats = LatentStats::fit(&spec, task.image_size, images.iter().copied());
        let codec = LatentCodec::new(&cfg, &spec, task.image_size, stats);
        let dct = &codec.dct;
        // Orthonormal basis: <b_i, b_j> = δ_ij.
        let n = spec.block * spec.block;
        for i in 0..dct.terms {
            for j in 0..dct.terms {
                let d: f32 = (0..n).map(|k| dct.basis[i * n + k] * dct.basis[j * n + k]).sum();
                assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5, "<b{i}, b{j}> = {d}");
            }
        }
        let mut worst = 0f32;
        for img in images {
            let raw = dct.encode(img);
            // A projection: coding the (unclamped) decoded image again gives the same code.
            let again = dct.encode(&dct.decode(&raw, false));
            let drift = raw.iter().zip(&again).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(drift < 1e-4, "re-coding drift {drift}");
            // Standardisation is undone exactly, and the code keeps the coarse image.
            let back = codec.decode_image(&codec.encode_image(img));
            assert!(back.rmse(&dct.decode(&raw, true)) < 1e-5);
            worst = worst.max(img.rmse(&back));
        }
        println!("largest reconstruction RMSE {worst}");
        assert!(worst < 0.12, "reconstruction RMSE {worst}");
    }

    #[test]
    fn vectors_and_actions_round_trip() {
        let (task, spec, cfg, samples) = setup();
        let codec = LatentCodec::new(&cfg, &spec, task.image_size, LatentStats::identity(cfg.in_channels));
        let s = &samples[0];
        let x0 = codec.training_target(s);
        assert_eq!(x0.len(), codec.sample_len());
        let l = codec.layout();
        assert_eq!(codec.frame(&x0, l.primary_frame.unwrap()), codec.encode_image(&s.observation.image));
        assert_eq!(codec.frame(&x0, l.future_wrist_frame.unwrap()), codec.encode_image(&s.future.wrist));
        let t = codec.batch(&[&x0], &Device::Cpu).unwrap();
        let actions = codec.actions(&t).unwrap();
        for (a, b) in actions.iter().zip(&s.actions) {
            assert!((a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6);
        }
        let proprio = l.read_future_proprio(&t).unwrap().unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in proprio.iter().zip(&s.future.proprio) {
            assert!((a - b).abs() < 1e-6);
        }
        let v = l.read_value_raw(&t).unwrap().unwrap().to_vec1::<f32>().unwrap()[0];
        assert!(((v + 1.0) / 2.0 - s.value).abs() < 1e-6);
        // The condition holds the observation frames only.
        let c = codec.condition(&s.observation);
        for t in 0..l.conditioning_frames {
            assert_eq!(codec.frame(&c, t), codec.frame(&x0, t));
        }
        assert!(codec.frame(&c, l.action_frame).iter().all(|&v| v == 0.0));
    }
}
