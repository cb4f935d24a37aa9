//! The Qwen3-VL processor in Rust: the Qwen2-VL image processor (smart_resize rule, rescale,
//! normalise, temporal repeat, patches in merge-block order), the chat prompt Motus builds
//! (motus.md §3) and a `tokenizer.json` wrapper.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use tokenizers::Tokenizer;

use crate::config::Config;
use crate::model::Inputs;
use crate::position::Grid;

/// A problem preparing a prompt.
#[derive(Debug, thiserror::Error)]
pub enum ProcessorError {
    #[error("image {height}×{width}×{channels}: {reason}")]
    Image { height: usize, width: usize, channels: usize, reason: String },
    #[error(
        "image {height}×{width} would be resized to {to_height}×{to_width} (smart_resize); resampling is not implemented — pass an image of that size"
    )]
    NeedsResize { height: usize, width: usize, to_height: usize, to_width: usize },
    #[error("image {height}×{width}: aspect ratio above 200")]
    AspectRatio { height: usize, width: usize },
    #[error("tokenizer {path}: {reason}")]
    Tokenizer { path: PathBuf, reason: String },
    #[error("tokenizer: special token `{token}` is {found}, the config expects id {expected}")]
    SpecialToken { token: String, found: String, expected: u32 },
    #[error(transparent)]
    Checkpoint(#[from] wamachine_core::checkpoint::CheckpointError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// An 8-bit RGB image, `[H, W, 3]` row-major (what the HF processor receives as a PIL image).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    height: usize,
    width: usize,
    data: Vec<u8>,
}

impl RgbImage {
    pub fn new(height: usize, width: usize, data: Vec<u8>) -> Result<Self, ProcessorError> {
        if data.len() != height * width * 3 || height == 0 || width == 0 {
            let reason = format!("{} bytes", data.len());
            return Err(ProcessorError::Image { height, width, channels: 3, reason });
        }
        Ok(Self { height, width, data })
    }

    /// From a `[H, W, 3]` u8 tensor.
    pub fn from_tensor(t: &Tensor) -> Result<Self, ProcessorError> {
        let (h, w, c) = t.dims3()?;
        if c != 3 || t.dtype() != candle_core::DType::U8 {
            let reason = format!("expected [H, W, 3] u8, got {:?}", t.dtype());
            return Err(ProcessorError::Image { height: h, width: w, channels: c, reason });
        }
        Self::new(h, w, t.flatten_all()?.to_vec1::<u8>()?)
    }

    /// From `[H, W, 3]` floats in [0, 1] the way Motus's deploy code makes its PIL image
    /// (`_tensor_to_pil_image`): clamp to [0, 1], `× 255` in f32, truncate to u8.
    pub fn from_unit_float(height: usize, width: usize, data: &[f32]) -> Result<Self, ProcessorError> {
        Self::new(height, width, data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8).collect())
    }

    pub fn height(&self) -> usize {
        self.height
    }

    pub fn width(&self) -> usize {
        self.width
    }

    fn at(&self, y: usize, x: usize, c: usize) -> u8 {
        self.data[(y * self.width + x) * 3 + c]
    }
}

/// How rescale (×1/255) and normalisation are rounded; the two differ by at most one f32 ulp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Normalize {
    /// `Qwen2VLImageProcessor` (numpy): `f32(u · f64(1/255))`, then `(v − mean) / std` in f32.
    Separate,
    /// `Qwen2VLImageProcessorFast` (torch, what `AutoProcessor` loads for Qwen3-VL):
    /// `(f32(u) − mean/r) / (std/r)` in f32.
    Fused,
}

/// HF `Qwen2VLImageProcessor(Fast)` for one image (`image_grid_thw` t = 1).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageProcessor {
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
    pub rescale_factor: f64,
    /// `size.shortest_edge` (a pixel count despite the name).
    pub min_pixels: usize,
    /// `size.longest_edge` (a pixel count).
    pub max_pixels: usize,
    /// `do_resize`: the image must already have its smart_resize size (resampling is not
    /// implemented); off, any multiple of `patch_size · merge_size` is taken as is.
    pub do_resize: bool,
    pub normalize: Normalize,
}

impl ImageProcessor {
    /// `preprocessor_config.json` of Qwen/Qwen3-VL-2B-Instruct (fast processor).
    pub fn qwen3_vl() -> Self {
        Self {
            patch_size: 16,
            temporal_patch_size: 2,
            merge_size: 2,
            image_mean: [0.5; 3],
            image_std: [0.5; 3],
            rescale_factor: 1.0 / 255.0,
            min_pixels: 65_536,
            max_pixels: 16_777_216,
            do_resize: true,
            normalize: Normalize::Fused,
        }
    }

    /// [`Self::qwen3_vl`] with the patch sizes of `cfg`.
    pub fn for_config(cfg: &Config) -> Self {
        let v = &cfg.vision;
        Self {
            patch_size: v.patch_size,
            temporal_patch_size: v.temporal_patch_size,
            merge_size: v.spatial_merge_size,
            ..Self::qwen3_vl()
        }
    }

    /// HF `smart_resize` with factor `patch · merge`: both sides rounded (half to even) to
    /// multiples of the factor; if the area exceeds `max_pixels`, both scaled by
    /// `β = sqrt(H·W / max)` and floored to multiples (at least one factor); if below
    /// `min_pixels`, scaled by `β = sqrt(min / (H·W))` and ceiled to multiples.
    pub fn smart_resize(&self, height: usize, width: usize) -> Result<(usize, usize), ProcessorError> {
        if height.max(width) as f64 / height.min(width).max(1) as f64 > 200.0 {
            return Err(ProcessorError::AspectRatio { height, width });
        }
        let f = (self.patch_size * self.merge_size) as f64;
        let (h, w) = (height as f64, width as f64);
        let (mut hb, mut wb) = ((h / f).round_ties_even() * f, (w / f).round_ties_even() * f);
        if hb * wb > self.max_pixels as f64 {
            let beta = (h * w / self.max_pixels as f64).sqrt();
            hb = f.max((h / beta / f).floor() * f);
            wb = f.max((w / beta / f).floor() * f);
        } else if hb * wb < self.min_pixels as f64 {
            let beta = (self.min_pixels as f64 / (h * w)).sqrt();
            hb = (h * beta / f).ceil() * f;
            wb = (w * beta / f).ceil() * f;
        }
        Ok((hb as usize, wb as usize))
    }

    /// `pixel_values` `[h·w, C·T·P·P]` (f32) and the grid (1, H/P, W/P) of one image: rows in
    /// merge-block order (h/m, w/m, m, m), features (C, T, P, P) with the frame repeated over
    /// the temporal patch.
    pub fn preprocess(&self, image: &RgbImage, device: &Device) -> Result<(Tensor, Grid), ProcessorError> {
        let (height, width) = (image.height, image.width);
        if self.do_resize {
            let (to_height, to_width) = self.smart_resize(height, width)?;
            if (to_height, to_width) != (height, width) {
                return Err(ProcessorError::NeedsResize { height, width, to_height, to_width });
            }
        }
        let (p, m, tp) = (self.patch_size, self.merge_size, self.temporal_patch_size);
        if !height.is_multiple_of(p * m) || !width.is_multiple_of(p * m) {
            let reason = format!("sides must be multiples of patch_size · merge_size = {}", p * m);
            return Err(ProcessorError::Image { height, width, channels: 3, reason });
        }
        let value = |c: usize, u: u8| -> f32 {
            match self.normalize {
                Normalize::Separate => {
                    ((u as f64 * self.rescale_factor) as f32 - self.image_mean[c]) / self.image_std[c]
                }
                Normalize::Fused => {
                    let mean = (self.image_mean[c] as f64 / self.rescale_factor) as f32;
                    let std = (self.image_std[c] as f64 / self.rescale_factor) as f32;
                    (u as f32 - mean) / std
                }
            }
        };
        let (gh, gw) = (height / p, width / p);
        let mut data = Vec::with_capacity(height * width * 3 * tp);
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for ih in 0..m {
                    for iw in 0..m {
                        let (y0, x0) = ((bh * m + ih) * p, (bw * m + iw) * p);
                        for c in 0..3 {
                            for _ in 0..tp {
                                for py in 0..p {
                                    data.extend((0..p).map(|px| value(c, image.at(y0 + py, x0 + px, c))));
                                }
                            }
                        }
                    }
                }
            }
        }
        let pixels = Tensor::from_vec(data, (gh * gw, 3 * tp * p * p), device)?;
        Ok((pixels, Grid::new(1, gh, gw)))
    }
}

/// The chat text of one user turn whose content is [text, image], without a generation prompt
/// (Motus deploy, motus.md §3), with the image-pad token repeated once per image token (the
/// processor's expansion): `<|im_start|>user\n{text}<|vision_start|><|image_pad|>×n<|vision_end|><|im_end|>\n`.
pub fn text_then_image_turn(text: &str, image_tokens: usize) -> String {
    format!(
        "<|im_start|>user\n{text}<|vision_start|>{}<|vision_end|><|im_end|>\n",
        "<|image_pad|>".repeat(image_tokens)
    )
}

/// Tokenizer + image processor of a Qwen3-VL checkpoint.
pub struct Processor {
    tokenizer: Tokenizer,
    image: ImageProcessor,
}

impl Processor {
    /// Checks that the tokenizer's special tokens carry the config's ids.
    pub fn new(tokenizer: Tokenizer, image: ImageProcessor, cfg: &Config) -> Result<Self, ProcessorError> {
        for (token, expected) in [
            ("<|image_pad|>", cfg.image_token_id),
            ("<|vision_start|>", cfg.vision_start_token_id),
            ("<|vision_end|>", cfg.vision_end_token_id),
        ] {
            let found = tokenizer.token_to_id(token);
            if found != Some(expected) {
                let found = found.map_or("missing".into(), |id| format!("id {id}"));
                return Err(ProcessorError::SpecialToken { token: token.into(), found, expected });
            }
        }
        Ok(Self { tokenizer, image })
    }

    /// From a `tokenizer.json` file.
    pub fn from_file(path: impl AsRef<Path>, image: ImageProcessor, cfg: &Config) -> Result<Self, ProcessorError> {
        let path = path.as_ref();
        let tokenizer = Tokenizer::from_file(path)
            .map_err(|e| ProcessorError::Tokenizer { path: path.into(), reason: e.to_string() })?;
        Self::new(tokenizer, image, cfg)
    }

    /// From the `tokenizer.json` of `repo` (e.g. `Qwen/Qwen3-VL-2B-Instruct`) in the local
    /// Hugging Face cache (never the network).
    pub fn from_hf_cache(repo: &str, image: ImageProcessor, cfg: &Config) -> Result<Self, ProcessorError> {
        let path = wamachine_core::checkpoint::resolve(&format!("{repo}:tokenizer.json"))?;
        Self::from_file(path, image, cfg)
    }

    pub fn image_processor(&self) -> &ImageProcessor {
        &self.image
    }

    /// Token ids of `text` (special tokens in the text are matched whole).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, ProcessorError> {
        let enc = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| ProcessorError::Tokenizer { path: "<loaded>".into(), reason: e.to_string() })?;
        Ok(enc.get_ids().to_vec())
    }

    /// Motus's VLM prompt for (instruction text, observation image), batch 1.
    pub fn motus_prompt(&self, text: &str, image: &RgbImage, device: &Device) -> Result<Inputs, ProcessorError> {
        let (pixel_values, grid) = self.image.preprocess(image, device)?;
        let ids = self.encode(&text_then_image_turn(text, grid.tokens(self.image.merge_size)))?;
        let n = ids.len();
        Ok(Inputs {
            input_ids: Tensor::from_vec(ids, (1, n), device)?,
            attention_mask: Some(Tensor::ones((1, n), candle_core::DType::U32, device)?),
            pixel_values: Some(pixel_values),
            image_grid_thw: vec![grid],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_rule() {
        let p = ImageProcessor::qwen3_vl();
        // Motus's 384×320 observation is a fixed point
        assert_eq!(p.smart_resize(384, 320).unwrap(), (384, 320));
        // round half to even: 400/32 = 12.5 → 12, 336/32 = 10.5 → 10
        assert_eq!(p.smart_resize(400, 336).unwrap(), (384, 320));
        // below min_pixels (65536): 64×96 → β = sqrt(65536 / 6144) = 3.266, ceil(6.53) = 7, ceil(9.8) = 10
        assert_eq!(p.smart_resize(64, 96).unwrap(), (224, 320));
        // above max_pixels (4096²): 8192×8192 → β = 2 → 4096×4096
        assert_eq!(p.smart_resize(8192, 8192).unwrap(), (4096, 4096));
        assert!(matches!(p.smart_resize(10, 2500), Err(ProcessorError::AspectRatio { .. })));
    }

    #[test]
    fn patches_in_merge_order_with_temporal_repeat() {
        // 4×4 image, patch 1, merge 2, temporal 2 → grid (1, 4, 4), 16 rows of 3·2 features
        let p = ImageProcessor {
            patch_size: 1,
            merge_size: 2,
            do_resize: false,
            normalize: Normalize::Separate,
            ..ImageProcessor::qwen3_vl()
        };
        let data: Vec<u8> = (0..16).flat_map(|i| [i as u8 * 10, 255, 0]).collect();
        let img = RgbImage::new(4, 4, data).unwrap();
        let (pv, grid) = p.preprocess(&img, &Device::Cpu).unwrap();
        assert_eq!(grid, Grid::new(1, 4, 4));
        let pv = pv.to_vec2::<f32>().unwrap();
        // row 2 = block (0, 0), (ih, iw) = (1, 0) → pixel (1, 0) = index 4 → red 40
        let red = ((40.0f64 / 255.0) as f32 - 0.5) / 0.5;
        assert_eq!(pv[2], vec![red, red, 1.0, 1.0, -1.0, -1.0]);
        // row 4 = block (0, 1) first patch → pixel (0, 2)
        assert_eq!(pv[4][0], ((20.0f64 / 255.0) as f32 - 0.5) / 0.5);
        // fused rounding differs by at most one ulp
        let fused = ImageProcessor { normalize: Normalize::Fused, ..p.clone() };
        let pf = fused.preprocess(&img, &Device::Cpu).unwrap().0.to_vec2::<f32>().unwrap();
        assert_eq!(pf[2][0], (40.0f32 - 127.5) / 127.5);
        for (a, b) in pf.iter().flatten().zip(pv.iter().flatten()) {
            assert!((a - b).abs() <= f32::EPSILON, "{a} vs {b}");
        }
        // resizing is refused, non-multiples are refused
        let resize = ImageProcessor { do_resize: true, ..p.clone() };
        assert!(matches!(resize.preprocess(&img, &Device::Cpu), Err(ProcessorError::NeedsResize { .. })));
        let odd = RgbImage::new(3, 4, vec![0; 36]).unwrap();
        assert!(matches!(p.preprocess(&odd, &Device::Cpu), Err(ProcessorError::Image { .. })));
    }

    #[test]
    fn unit_float_images_truncate_like_motus() {
        let img = RgbImage::from_unit_float(1, 1, &[0.5, 1.2, 0.999]).unwrap();
        assert_eq!(img.data, vec![127, 255, 254]);
    }

    #[test]
    fn chat_turn_layout() {
        assert_eq!(
            text_then_image_turn("pick", 2),
            "<|im_start|>user\npick<|vision_start|><|image_pad|><|image_pad|><|vision_end|><|im_end|>\n"
        );
    }
}
