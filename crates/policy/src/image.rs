//! Camera images on the host and the pixel operations the three pipelines apply before the
//! VAE: flips, antialiased bilinear resize, center crops, tiling and letterbox padding, value
//! scaling. Everything is deterministic f32 arithmetic on `[H, W, C]` row-major buffers (no
//! intermediate 8-bit rounding).

use candle_core::{Device, Tensor};

use crate::error::{PolicyError, Result};

/// An image `[H, W, C]` row-major, values as given (8-bit cameras: 0..255).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    height: usize,
    width: usize,
    channels: usize,
    data: Vec<f32>,
}

impl Image {
    /// From `[H, W, C]` row-major floats; the length must be `H·W·C`.
    pub fn new(height: usize, width: usize, channels: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != height * width * channels || height == 0 || width == 0 || channels == 0 {
            return Err(PolicyError::image(
                "image",
                format!("{} values for [{height}, {width}, {channels}]", data.len()),
            ));
        }
        Ok(Self { height, width, channels, data })
    }

    /// From an 8-bit `[H, W, C]` buffer (a camera frame).
    pub fn from_u8(height: usize, width: usize, channels: usize, data: &[u8]) -> Result<Self> {
        Self::new(height, width, channels, data.iter().map(|&v| f32::from(v)).collect())
    }

    /// From a `[H, W, C]` tensor of any dtype.
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let (h, w, c) = t.dims3()?;
        let data = t.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        Self::new(h, w, c, data)
    }

    /// A constant image.
    pub fn filled(height: usize, width: usize, channels: usize, value: f32) -> Self {
        Self { height, width, channels, data: vec![value; height * width * channels] }
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    /// `[H, W, C]` row-major values.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Value at row `y`, column `x`, channel `c`.
    pub fn at(&self, y: usize, x: usize, c: usize) -> f32 {
        self.data[(y * self.width + x) * self.channels + c]
    }

    fn from_fn(height: usize, width: usize, channels: usize, f: impl Fn(usize, usize, usize) -> f32) -> Self {
        let mut data = Vec::with_capacity(height * width * channels);
        for y in 0..height {
            for x in 0..width {
                for c in 0..channels {
                    data.push(f(y, x, c));
                }
            }
        }
        Self { height, width, channels, data }
    }

    /// Rows reversed (Cosmos: LIBERO's renderer is upside down).
    pub fn flip_vertical(&self) -> Self {
        Self::from_fn(self.height, self.width, self.channels, |y, x, c| self.at(self.height - 1 - y, x, c))
    }

    /// Rows and columns reversed (Fast-WAM's 180° rotation).
    pub fn rotate_180(&self) -> Self {
        Self::from_fn(self.height, self.width, self.channels, |y, x, c| {
            self.at(self.height - 1 - y, self.width - 1 - x, c)
        })
    }

    /// The `height × width` window whose top-left corner is `(top, left)`.
    pub fn crop(&self, top: usize, left: usize, height: usize, width: usize) -> Result<Self> {
        if top + height > self.height || left + width > self.width || height == 0 || width == 0 {
            return Err(PolicyError::image(
                "image",
                format!("crop {height}×{width} at ({top}, {left}) outside a {}×{} image", self.height, self.width),
            ));
        }
        Ok(Self::from_fn(height, width, self.channels, |y, x, c| self.at(top + y, left + x, c)))
    }

    /// The centered `height × width` window (offsets `(H − h) / 2`, `(W − w) / 2` floored, as
    /// torchvision's `center_crop` for even differences and PIL's `crop` box rounding).
    pub fn center_crop(&self, height: usize, width: usize) -> Result<Self> {
        if height > self.height || width > self.width {
            return Err(PolicyError::image(
                "image",
                format!("center crop {height}×{width} larger than the {}×{} image", self.height, self.width),
            ));
        }
        self.crop((self.height - height) / 2, (self.width - width) / 2, height, width)
    }

    /// Antialiased bilinear resize (PIL's `BILINEAR` resampling filter, i.e. a triangle filter
    /// whose support grows with the downscale factor; plain bilinear with half-pixel centers when
    /// upscaling), separable: columns first, then rows.
    pub fn resize(&self, height: usize, width: usize) -> Result<Self> {
        if height == 0 || width == 0 {
            return Err(PolicyError::image("image", format!("resize to {height}×{width}")));
        }
        if (height, width) == (self.height, self.width) {
            return Ok(self.clone());
        }
        let cols = filter_weights(self.width, width);
        let rows = filter_weights(self.height, height);
        let c = self.channels;
        // horizontal pass: [H, width, C]
        let mut tmp = vec![0f32; self.height * width * c];
        for y in 0..self.height {
            for (x, (start, weights)) in cols.iter().enumerate() {
                for ch in 0..c {
                    let mut acc = 0f32;
                    for (k, w) in weights.iter().enumerate() {
                        acc += w * self.at(y, start + k, ch);
                    }
                    tmp[(y * width + x) * c + ch] = acc;
                }
            }
        }
        // vertical pass: [height, width, C]
        let mut out = vec![0f32; height * width * c];
        for (y, (start, weights)) in rows.iter().enumerate() {
            for x in 0..width {
                for ch in 0..c {
                    let mut acc = 0f32;
                    for (k, w) in weights.iter().enumerate() {
                        acc += w * tmp[((start + k) * width + x) * c + ch];
                    }
                    out[(y * width + x) * c + ch] = acc;
                }
            }
        }
        Self::new(height, width, c, out)
    }

    /// Resize to `height × width` after cropping the largest centered window of that aspect
    /// ratio (Fast-WAM's center-crop-resize; a plain resize when the aspect ratios agree).
    pub fn center_crop_resize(&self, height: usize, width: usize) -> Result<Self> {
        // the crop keeps the full extent along the limiting side
        let (ch, cw) = match (self.width * height).cmp(&(self.height * width)) {
            std::cmp::Ordering::Greater => {
                (self.height, ((self.height * width) as f64 / height as f64).round() as usize)
            }
            std::cmp::Ordering::Less => (((self.width * height) as f64 / width as f64).round() as usize, self.width),
            std::cmp::Ordering::Equal => (self.height, self.width),
        };
        self.center_crop(ch, cw)?.resize(height, width)
    }

    /// Side-by-side concatenation (same height and channels).
    pub fn hconcat(parts: &[&Image]) -> Result<Self> {
        let first = parts.first().ok_or_else(|| PolicyError::image("image", "nothing to concatenate"))?;
        if parts.iter().any(|p| p.height != first.height || p.channels != first.channels) {
            let sizes: Vec<String> = parts.iter().map(|p| format!("{}×{}", p.height, p.width)).collect();
            return Err(PolicyError::image("image", format!("cannot place {} side by side", sizes.join(", "))));
        }
        let width = parts.iter().map(|p| p.width).sum();
        let mut data = Vec::with_capacity(first.height * width * first.channels);
        for y in 0..first.height {
            for p in parts {
                let row = y * p.width * p.channels;
                data.extend_from_slice(&p.data[row..row + p.width * p.channels]);
            }
        }
        Self::new(first.height, width, first.channels, data)
    }

    /// One above the other (same width and channels).
    pub fn vconcat(parts: &[&Image]) -> Result<Self> {
        let first = parts.first().ok_or_else(|| PolicyError::image("image", "nothing to stack"))?;
        if parts.iter().any(|p| p.width != first.width || p.channels != first.channels) {
            let sizes: Vec<String> = parts.iter().map(|p| format!("{}×{}", p.height, p.width)).collect();
            return Err(PolicyError::image("image", format!("cannot stack {} vertically", sizes.join(", "))));
        }
        let height = parts.iter().map(|p| p.height).sum();
        let data = parts.iter().flat_map(|p| p.data.iter().copied()).collect();
        Self::new(height, first.width, first.channels, data)
    }

    /// Aspect-preserving resize into `height × width` with `fill` padding, the resized image
    /// centered (the padding split floor / ceil, the odd pixel after). The scale is
    /// `min(height / H, width / W)`; the resized sides are rounded to the nearest integer.
    pub fn letterbox(&self, height: usize, width: usize, fill: f32) -> Result<Self> {
        let scale = (height as f64 / self.height as f64).min(width as f64 / self.width as f64);
        let rh = ((self.height as f64 * scale).round() as usize).clamp(1, height);
        let rw = ((self.width as f64 * scale).round() as usize).clamp(1, width);
        let inner = self.resize(rh, rw)?;
        let (top, left) = ((height - rh) / 2, (width - rw) / 2);
        Ok(Self::from_fn(height, width, self.channels, |y, x, c| {
            if y >= top && y < top + rh && x >= left && x < left + rw {
                inner.at(y - top, x - left, c)
            } else {
                fill
            }
        }))
    }

    /// Every value mapped by `a·v + b`.
    pub fn affine(&self, a: f32, b: f32) -> Self {
        self.map(|v| a * v + b)
    }

    /// Every value mapped by `f` (the models' value scalings, written as their specs do).
    pub fn map(&self, f: impl Fn(f32) -> f32) -> Self {
        Self { data: self.data.iter().map(|v| f(*v)).collect(), ..self.clone() }
    }

    /// `[C, H, W]` f32 tensor.
    pub fn to_chw(&self, device: &Device) -> Result<Tensor> {
        let t = Tensor::from_slice(&self.data, (self.height, self.width, self.channels), device)?;
        Ok(t.permute((2, 0, 1))?.contiguous()?)
    }

    /// From a `[C, H, W]` tensor.
    pub fn from_chw(t: &Tensor) -> Result<Self> {
        Self::from_tensor(&t.permute((1, 2, 0))?)
    }
}

/// Per output index: the first source index and the normalized weights (PIL `precompute_coeffs`
/// with the bilinear triangle filter, support 1).
fn filter_weights(input: usize, output: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = input as f64 / output as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale;
    (0..output)
        .map(|i| {
            let center = (i as f64 + 0.5) * scale;
            let lo = ((center - support + 0.5).floor().max(0.0)) as usize;
            let hi = ((center + support + 0.5).floor() as usize).min(input);
            let mut w: Vec<f64> = (lo..hi)
                .map(|j| {
                    let d = ((j as f64 - center + 0.5) / filterscale).abs();
                    if d < 1.0 {
                        1.0 - d
                    } else {
                        0.0
                    }
                })
                .collect();
            let total: f64 = w.iter().sum();
            if total > 0.0 {
                w.iter_mut().for_each(|v| *v /= total);
            }
            (lo, w.into_iter().map(|v| v as f32).collect())
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gray(h: usize, w: usize, v: &[f32]) -> Image {
        Image::new(h, w, 1, v.to_vec()).unwrap()
    }

    #[test]
    fn flips_and_rotation() {
        let im = gray(2, 3, &[1., 2., 3., 4., 5., 6.]);
        assert_eq!(im.flip_vertical().data(), &[4., 5., 6., 1., 2., 3.]);
        assert_eq!(im.rotate_180().data(), &[6., 5., 4., 3., 2., 1.]);
    }

    #[test]
    fn downscale_is_antialiased_like_pil() {
        // 4 → 2: scale 2, support 2; output 0 centered at 1.0 sees sources 0, 1, 2 with
        // triangle weights 0.75, 0.75, 0.25 (÷ 1.75); output 1 sees 1, 2, 3 with 0.25, 0.75, 0.75
        let im = gray(1, 4, &[0., 10., 20., 30.]);
        let r = im.resize(1, 2).unwrap();
        let want = [(0.0 * 0.75 + 10.0 * 0.75 + 20.0 * 0.25) / 1.75, (10.0 * 0.25 + 20.0 * 0.75 + 30.0 * 0.75) / 1.75];
        for (a, b) in r.data().iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        // constant images stay constant, rows and columns alike
        let c = Image::filled(6, 5, 3, 7.5).resize(4, 3).unwrap();
        assert!(c.data().iter().all(|v| (v - 7.5).abs() < 1e-5));
    }

    #[test]
    fn upscale_is_half_pixel_bilinear() {
        // 2 → 4: outputs centered at 0.25, 0.75, 1.25, 1.75 in source units; edges clamp
        let im = gray(1, 2, &[0., 8.]);
        assert_eq!(im.resize(1, 4).unwrap().data(), &[0., 2., 6., 8.]);
        // and along rows
        let im = gray(2, 1, &[0., 8.]);
        assert_eq!(im.resize(4, 1).unwrap().data(), &[0., 2., 6., 8.]);
    }

    #[test]
    fn crops_concats_and_letterbox() {
        let im = gray(4, 4, &(0..16).map(|v| v as f32).collect::<Vec<_>>());
        assert_eq!(im.center_crop(2, 2).unwrap().data(), &[5., 6., 9., 10.]);
        assert!(im.center_crop(5, 2).is_err());
        let a = gray(1, 2, &[1., 2.]);
        let b = gray(1, 1, &[3.]);
        assert_eq!(Image::hconcat(&[&a, &b]).unwrap().data(), &[1., 2., 3.]);
        assert_eq!(Image::vconcat(&[&a, &a]).unwrap().data(), &[1., 2., 1., 2.]);
        assert!(Image::vconcat(&[&a, &b]).is_err());
        // 1×2 into 4×2: scale min(4, 1) = 1, one row of padding above... (4 − 1)/2 = 1 row above, 2 below
        let l = a.letterbox(4, 2, -9.0).unwrap();
        assert_eq!(l.data(), &[-9., -9., 1., 2., -9., -9., -9., -9.]);
        // center-crop-resize of a 2×4 to 2×2 crops the middle 2×2, then keeps it
        let w = gray(2, 4, &[0., 1., 2., 3., 4., 5., 6., 7.]);
        assert_eq!(w.center_crop_resize(2, 2).unwrap().data(), &[1., 2., 5., 6.]);
    }

    #[test]
    fn tensor_round_trip_is_chw() {
        let im = Image::new(1, 2, 3, vec![1., 2., 3., 4., 5., 6.]).unwrap();
        let t = im.to_chw(&Device::Cpu).unwrap();
        assert_eq!(t.to_vec3::<f32>().unwrap(), vec![vec![vec![1., 4.]], vec![vec![2., 5.]], vec![vec![3., 6.]]]);
        assert_eq!(Image::from_chw(&t).unwrap(), im);
        assert_eq!(im.affine(2.0, -1.0).data(), &[1., 3., 5., 7., 9., 11.]);
    }
}
