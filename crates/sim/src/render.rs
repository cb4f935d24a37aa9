//! Rendering the arena to a small RGB image, anti-aliased so the pixels are continuous (in
//! fact Lipschitz) functions of the object positions: small motions give small image changes.

use std::path::Path;

use wamachine_policy::Image;

/// Background colour of the arena.
pub const BACKGROUND: [f32; 3] = [0.10, 0.10, 0.12];

/// A rendered RGB frame, channel-major (`[3, size, size]`), values in [0, 1]. Row 0 is the top of the
/// arena (y = +1), column 0 its left edge (x = −1).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    size: usize,
    data: Vec<f32>,
}

impl Frame {
    /// An image filled with one colour.
    pub fn filled(size: usize, color: [f32; 3]) -> Self {
        let mut data = Vec::with_capacity(3 * size * size);
        for c in color {
            data.extend(std::iter::repeat_n(c, size * size));
        }
        Self { size, data }
    }

    /// An image from channel-major data (`3·size·size` values).
    pub fn from_chw(size: usize, data: Vec<f32>) -> Option<Self> {
        (data.len() == 3 * size * size).then_some(Self { size, data })
    }

    pub fn size(&self) -> usize {
        self.size
    }

    /// Channel-major values in [0, 1].
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    pub fn pixel(&self, channel: usize, row: usize, col: usize) -> f32 {
        self.data[(channel * self.size + row) * self.size + col]
    }

    /// The frame of a square RGB camera image `[size, size, 3]`.
    pub fn from_image(image: &Image) -> Self {
        let (s, d) = (image.height(), image.data());
        Self { size: s, data: (0..3 * s * s).map(|i| d[(i % (s * s)) * 3 + i / (s * s)]).collect() }
    }

    /// The frame as the road's camera image `[size, size, 3]` (values in [0, 1] as rendered).
    pub fn to_image(&self) -> Image {
        let n = self.size * self.size;
        let hwc = (0..3 * n).map(|i| self.data[(i % 3) * n + i / 3]).collect();
        Image::new(self.size, self.size, 3, hwc).expect("3·size² values")
    }

    /// 8-bit values (`round(255·v)`), channel-major.
    pub fn to_u8(&self) -> Vec<u8> {
        self.data.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
    }

    /// Root-mean-square difference to another image of the same size, in [0, 1] units.
    pub fn rmse(&self, other: &Frame) -> f32 {
        assert_eq!(self.size, other.size, "rmse of images of different sizes");
        let s: f64 = self.data.iter().zip(&other.data).map(|(a, b)| ((a - b) as f64).powi(2)).sum();
        (s / self.data.len() as f64).sqrt() as f32
    }

    /// Interleaved 8-bit RGB rows, upscaled `scale`× by pixel repetition.
    fn rgb_rows(&self, scale: usize) -> (usize, Vec<u8>) {
        let scale = scale.max(1);
        let n = self.size * scale;
        let bytes = self.to_u8();
        let mut out = Vec::with_capacity(3 * n * n);
        for r in 0..n {
            for c in 0..n {
                for ch in 0..3 {
                    out.push(bytes[(ch * self.size + r / scale) * self.size + c / scale]);
                }
            }
        }
        (n, out)
    }

    /// Writes a PNG, upscaled `scale`× by pixel repetition (for looking at it).
    pub fn write_png(&self, path: &Path, scale: usize) -> std::io::Result<()> {
        let (n, rgb) = self.rgb_rows(scale);
        std::fs::write(path, encode_png(n, n, &rgb))
    }

    /// Images side by side, separated by `gap` background-coloured columns (all the same size).
    pub fn hstack(images: &[&Frame], gap: usize) -> (usize, usize, Vec<u8>) {
        let size = images.first().map_or(0, |i| i.size);
        let width = images.len() * size + images.len().saturating_sub(1) * gap;
        let mut rgb = vec![255u8; 3 * width * size];
        for (k, img) in images.iter().enumerate() {
            assert_eq!(img.size, size, "hstack of images of different sizes");
            let (_, rows) = img.rgb_rows(1);
            for r in 0..size {
                let dst = 3 * (r * width + k * (size + gap));
                rgb[dst..dst + 3 * size].copy_from_slice(&rows[3 * r * size..3 * (r + 1) * size]);
            }
        }
        (width, size, rgb)
    }
}

/// A minimal PNG encoder: 8-bit RGB, no filtering, stored (uncompressed) deflate blocks.
pub fn encode_png(width: usize, height: usize, rgb: &[u8]) -> Vec<u8> {
    assert_eq!(rgb.len(), 3 * width * height, "encode_png: {width}×{height} RGB needs {} bytes", 3 * width * height);
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend((data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend(kind);
        out.extend(data);
        let crc = crc32(&out[start..]);
        out.extend(crc.to_be_bytes());
    }
    let mut raw = Vec::with_capacity((3 * width + 1) * height);
    for row in rgb.chunks(3 * width) {
        raw.push(0); // filter: none
        raw.extend(row);
    }
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = raw.chunks(65535).collect();
    for (i, block) in blocks.iter().enumerate() {
        z.push(u8::from(i + 1 == blocks.len()));
        let len = block.len() as u16;
        z.extend(len.to_le_bytes());
        z.extend((!len).to_le_bytes());
        z.extend(*block);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + x as u32) % 65521;
        b = (b + a) % 65521;
    }
    z.extend(((b << 16) | a).to_be_bytes());
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend((width as u32).to_be_bytes());
    ihdr.extend((height as u32).to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    out
}

/// A disk to draw: centre in arena coordinates, radius, colour and opacity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Disk {
    pub center: [f64; 2],
    pub radius: f64,
    pub color: [f32; 3],
    pub alpha: f32,
}

/// The square window of the arena a camera shows: centre and half-width in arena units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub center: [f64; 2],
    pub half_width: f64,
}

impl View {
    /// The whole arena [−1, 1]².
    pub const ARENA: View = View { center: [0.0, 0.0], half_width: 1.0 };
}

/// Colour of everything outside the arena (seen by a camera whose window leaves it).
pub const OUTSIDE: [f32; 3] = [0.45, 0.38, 0.30];

/// Draws `disks` in order (later ones on top) over the background, as seen through `view`.
/// Each disk covers a pixel with `clamp((r − d)/px + ½, 0, 1)·alpha`, `d` = distance from the
/// pixel centre, `px` = pixel width: a one-pixel linear edge. The region outside the arena is
/// drawn in [`OUTSIDE`] with the same one-pixel edge.
pub fn render(size: usize, view: View, disks: &[Disk]) -> Frame {
    let mut img = Frame::filled(size, BACKGROUND);
    let px = 2.0 * view.half_width / size as f64;
    let plane = size * size;
    let x_of = |c: usize| view.center[0] - view.half_width + (c as f64 + 0.5) * px;
    let y_of = |r: usize| view.center[1] + view.half_width - (r as f64 + 0.5) * px;
    let blend = |img: &mut Frame, r: usize, c: usize, color: &[f32; 3], cover: f32| {
        for (ch, &col) in color.iter().enumerate() {
            let v = &mut img.data[ch * plane + r * size + c];
            *v = cover * col + (1.0 - cover) * *v;
        }
    };
    if view.half_width + view.center[0].abs().max(view.center[1].abs()) > 1.0 - px {
        for r in 0..size {
            for c in 0..size {
                let out = x_of(c).abs().max(y_of(r).abs()) - 1.0;
                let cover = (out / px + 0.5).clamp(0.0, 1.0) as f32;
                if cover > 0.0 {
                    blend(&mut img, r, c, &OUTSIDE, cover);
                }
            }
        }
    }
    for disk in disks {
        // Only the pixels within r + px of the centre can be covered.
        let reach = disk.radius + px;
        let col_of = |x: f64| ((x - view.center[0] + view.half_width) / px - 0.5).floor();
        let row_of = |y: f64| ((view.center[1] + view.half_width - y) / px - 0.5).floor();
        let last = size as f64 - 1.0;
        let (lo_c, hi_c) = (col_of(disk.center[0] - reach).max(0.0), (col_of(disk.center[0] + reach) + 1.0).min(last));
        let (lo_r, hi_r) = (row_of(disk.center[1] + reach).max(0.0), (row_of(disk.center[1] - reach) + 1.0).min(last));
        if lo_c > hi_c || lo_r > hi_r {
            continue;
        }
        for r in lo_r as usize..=hi_r as usize {
            let y = y_of(r);
            for c in lo_c as usize..=hi_c as usize {
                let d = ((x_of(c) - disk.center[0]).powi(2) + (y - disk.center[1]).powi(2)).sqrt();
                let cover = ((disk.radius - d) / px + 0.5).clamp(0.0, 1.0) as f32 * disk.alpha;
                if cover > 0.0 {
                    blend(&mut img, r, c, &disk.color, cover);
                }
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    fn red(center: [f64; 2]) -> Disk {
        Disk { center, radius: 0.2, color: [1.0, 0.0, 0.0], alpha: 1.0 }
    }

    #[test]
    fn disk_lands_where_expected() {
        // Centre of the upper-left quadrant: x = −0.5, y = +0.5 → rows/cols around 8 of 32.
        let img = render(32, View::ARENA, &[red([-0.5, 0.5])]);
        assert!(img.pixel(0, 7, 7) > 0.99 && img.pixel(1, 7, 7) < 0.01);
        assert_eq!(img.pixel(0, 24, 24), BACKGROUND[0]);
        let mass: f32 = (0..32 * 32).map(|i| img.data()[i] - BACKGROUND[0]).sum();
        // Area π·0.2² of 4 → π·0.01·1024 ≈ 32 pixels of (1 − 0.1) excess red.
        let expected = std::f32::consts::PI * 0.01 * 1024.0 * (1.0 - BACKGROUND[0]);
        assert!((mass - expected).abs() / expected < 0.05, "{mass} vs {expected}");
    }

    #[test]
    fn rendering_is_continuous_in_position() {
        let a = render(32, View::ARENA, &[red([0.1, 0.0])]);
        let b = render(32, View::ARENA, &[red([0.1 + 1e-4, 0.0])]);
        let max = a.data().iter().zip(b.data()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        // Edge slope: one pixel width (1/16 of a unit) per full intensity step.
        assert!(max > 0.0 && max <= 1e-4 * 16.0 * 1.001, "{max}");
    }

    #[test]
    fn a_window_that_leaves_the_arena_shows_the_outside() {
        let view = View { center: [0.8, 0.0], half_width: 0.5 };
        let img = render(32, view, &[red([0.6, 0.0])]);
        // Column 9 (x ≈ 0.6): the disk; right edge (x ≈ 1.28): outside; left edge (x ≈ 0.32): floor.
        assert!(img.pixel(0, 16, 9) > 0.99);
        assert_eq!(img.pixel(2, 16, 31), OUTSIDE[2]);
        assert_eq!(img.pixel(2, 16, 0), BACKGROUND[2]);
        // Zoomed 2×: the disk covers about 4× the pixels of the arena view.
        let count = |img: &Frame| img.data()[..1024].iter().filter(|&&v| v > 0.5).count() as f64;
        let ratio = count(&img) / count(&render(32, View::ARENA, &[red([0.6, 0.0])]));
        assert!((ratio - 4.0).abs() < 0.6, "{ratio}");
    }

    #[test]
    fn png_has_the_signature_and_the_crc_of_the_spec() {
        let png = encode_png(2, 1, &[255, 0, 0, 0, 0, 255]);
        assert_eq!(&png[..8], &[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A]);
        // CRC of the IEND chunk is fixed by the format: AE 42 60 82.
        assert_eq!(&png[png.len() - 4..], &[0xAE, 0x42, 0x60, 0x82]);
    }

    #[test]
    fn later_disks_are_on_top_and_alpha_blends() {
        let white = Disk { center: [0.0, 0.0], radius: 0.1, color: [1.0; 3], alpha: 0.5 };
        let img = render(32, View::ARENA, &[red([0.0, 0.0]), white]);
        let (r, g) = (img.pixel(0, 16, 16), img.pixel(1, 16, 16));
        assert!((r - 1.0).abs() < 1e-6 && (g - 0.5).abs() < 1e-6, "{r} {g}");
    }
}
