//! Positions of the language model: the 3-D (t, h, w) M-RoPE position ids of a prompt
//! (HF `Qwen3VLModel.get_rope_index`) and the interleaved multimodal rotary table built from them
//! (HF `Qwen3VLTextRotaryEmbedding`).

use candle_core::{Device, Result, Tensor};

use crate::config::{Config, TextConfig};

/// A problem with a prompt's token layout or its image grids.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("prompt {batch}: image {image} needs {expected} image tokens from position {start}, found {found}")]
    ImageTokens { batch: usize, image: usize, start: usize, expected: usize, found: usize },
    #[error("the prompts hold {found} images but {grids} image grids were given")]
    ImageCount { found: usize, grids: usize },
    #[error("prompt {batch}: video tokens (id {token}) are not supported (images only)")]
    Video { batch: usize, token: u32 },
    #[error("image grid {grid:?} is not a whole number of {merge}×{merge} merge blocks")]
    Grid { grid: Grid, merge: usize },
    #[error("{what}: {detail}")]
    Shape { what: &'static str, detail: String },
}

impl From<InputError> for candle_core::Error {
    fn from(e: InputError) -> Self {
        candle_core::Error::wrap(e)
    }
}

/// The (t, h, w) patch grid of one image (HF `image_grid_thw` row), in vision patches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    pub t: usize,
    pub h: usize,
    pub w: usize,
}

impl Grid {
    pub fn new(t: usize, h: usize, w: usize) -> Self {
        Self { t, h, w }
    }

    /// Vision patches (rows of `pixel_values`).
    pub fn patches(&self) -> usize {
        self.t * self.h * self.w
    }

    /// Image tokens of the prompt after the merge² merger.
    pub fn tokens(&self, merge: usize) -> usize {
        self.patches() / (merge * merge)
    }

    /// Checks that the grid is a whole number of merge blocks.
    pub fn check(&self, merge: usize) -> std::result::Result<(), InputError> {
        if self.patches() == 0 || !self.h.is_multiple_of(merge) || !self.w.is_multiple_of(merge) {
            return Err(InputError::Grid { grid: *self, merge });
        }
        Ok(())
    }

    /// Rows of an `image_grid_thw` tensor `[n_images, 3]` (any integer dtype).
    pub fn from_tensor(thw: &Tensor) -> Result<Vec<Grid>> {
        let rows = thw.to_dtype(candle_core::DType::I64)?.to_vec2::<i64>()?;
        rows.iter()
            .map(|r| match r.as_slice() {
                &[t, h, w] if t > 0 && h > 0 && w > 0 => Ok(Grid::new(t as usize, h as usize, w as usize)),
                _ => Err(InputError::Shape { what: "image_grid_thw", detail: format!("row {r:?}") }.into()),
            })
            .collect()
    }
}

/// The 3-D position ids `[3, B, L]` of a batch of prompts and their rope deltas `[B, 1]`
/// (`max position + 1 − L`), host-side.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RopeIndex {
    batch: usize,
    len: usize,
    /// `[3, B, L]` row-major.
    positions: Vec<i64>,
    deltas: Vec<i64>,
}

impl RopeIndex {
    /// HF `get_rope_index` for image prompts (spec: encoders.md §2, the golden README):
    /// per prompt, the unmasked tokens are walked left to right; a text run continues the 1-D
    /// count on all three axes (from `max so far + 1`); an image of grid (t, h, w) occupies
    /// `t·(h/m)·(w/m)` tokens whose (t, h, w) ids are `start + (t_i, h_i, w_i)` over the merged
    /// grid, `start` = text length before it + the previous max + 1. Padding (mask 0) gets id 1.
    /// Without images (and with no grids) the ids are the 1-D `cumsum(mask) − 1`.
    ///
    /// `grids` are consumed in prompt order across the batch; every image is announced by
    /// `vision_start` followed by its image tokens.
    pub fn new(
        cfg: &Config,
        input_ids: &[Vec<u32>],
        attention_mask: Option<&[Vec<bool>]>,
        grids: &[Grid],
    ) -> std::result::Result<Self, InputError> {
        let batch = input_ids.len();
        let len = input_ids.first().map_or(0, Vec::len);
        if input_ids.iter().any(|r| r.len() != len) || len == 0 {
            return Err(InputError::Shape {
                what: "input_ids",
                detail: "prompts must be non-empty and of one length".into(),
            });
        }
        if let Some(mask) = attention_mask {
            if mask.len() != batch || mask.iter().any(|r| r.len() != len) {
                return Err(InputError::Shape { what: "attention_mask", detail: format!("must be [{batch}, {len}]") });
            }
        }
        let merge = cfg.vision.spatial_merge_size;
        let mut positions = vec![1i64; 3 * batch * len];
        let mut deltas = Vec::with_capacity(batch);
        let mut next_grid = 0;
        for (b, row) in input_ids.iter().enumerate() {
            let keep: Vec<usize> = (0..len).filter(|&l| attention_mask.is_none_or(|m| m[b][l])).collect();
            let tokens: Vec<u32> = keep.iter().map(|&l| row[l]).collect();
            if let Some(&token) = tokens.iter().find(|&&t| t == cfg.video_token_id) {
                return Err(InputError::Video { batch: b, token });
            }
            // [axis][token] over the kept tokens
            let mut ids: [Vec<i64>; 3] = Default::default();
            let mut st = 0;
            let images =
                tokens.windows(2).filter(|w| w[0] == cfg.vision_start_token_id && w[1] == cfg.image_token_id).count();
            for _ in 0..images {
                let ed = (st..tokens.len()).find(|&i| tokens[i] == cfg.image_token_id).unwrap_or(tokens.len());
                let grid =
                    *grids.get(next_grid).ok_or(InputError::ImageCount { found: next_grid + 1, grids: grids.len() })?;
                grid.check(merge)?;
                let (gt, gh, gw) = (grid.t, grid.h / merge, grid.w / merge);
                let n = gt * gh * gw;
                let found = tokens[ed..].iter().take(n).take_while(|&&t| t == cfg.image_token_id).count();
                if found != n {
                    return Err(InputError::ImageTokens {
                        batch: b,
                        image: next_grid,
                        start: keep[ed],
                        expected: n,
                        found,
                    });
                }
                next_grid += 1;
                let st_idx = ids[0].iter().chain(&ids[1]).chain(&ids[2]).max().map_or(0, |m| m + 1);
                for axis in &mut ids {
                    axis.extend((0..(ed - st) as i64).map(|i| st_idx + i));
                }
                let base = st_idx + (ed - st) as i64;
                for ti in 0..gt {
                    for hi in 0..gh {
                        for wi in 0..gw {
                            ids[0].push(base + ti as i64);
                            ids[1].push(base + hi as i64);
                            ids[2].push(base + wi as i64);
                        }
                    }
                }
                st = ed + n;
            }
            if st < tokens.len() {
                let st_idx = ids[0].iter().chain(&ids[1]).chain(&ids[2]).max().map_or(0, |m| m + 1);
                for axis in &mut ids {
                    axis.extend((0..(tokens.len() - st) as i64).map(|i| st_idx + i));
                }
            }
            for (axis, values) in ids.iter().enumerate() {
                for (&l, &v) in keep.iter().zip(values) {
                    positions[(axis * batch + b) * len + l] = v;
                }
            }
            let max = ids.iter().flatten().max().copied().unwrap_or(-1);
            deltas.push(max + 1 - len as i64);
        }
        if next_grid != grids.len() {
            return Err(InputError::ImageCount { found: next_grid, grids: grids.len() });
        }
        Ok(Self { batch, len, positions, deltas })
    }

    pub fn batch(&self) -> usize {
        self.batch
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Position id of token `l` of prompt `b` on `axis` (0 = t, 1 = h, 2 = w).
    pub fn get(&self, axis: usize, b: usize, l: usize) -> i64 {
        self.positions[(axis * self.batch + b) * self.len + l]
    }

    /// `[3, B, L]` (i64), HF's `position_ids`.
    pub fn position_ids(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.positions.clone(), (3, self.batch, self.len), device)
    }

    /// `[B, 1]` (i64), HF's `rope_deltas`.
    pub fn rope_deltas(&self, device: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.deltas.clone(), (self.batch, 1), device)
    }
}

/// The interleaved multimodal RoPE of the text model: head channel pair (k, k + d/2) rotates by
/// `pos_axis(k) · ω_k`, `ω_k = θ^(−2k/d)`, with axis(k) = h if k ≡ 1 (mod 3) and k < 3·section_h,
/// w if k ≡ 2 (mod 3) and k < 3·section_w, else t (HF `apply_interleaved_mrope`).
#[derive(Clone, Debug, PartialEq)]
pub struct MRope {
    /// `ω_k` in f32, as HF computes them: `1 / θ^(f32(2k) / d)` (rounded as `cfg.inv_freq` says).
    inv_freq: Vec<f32>,
    section: [usize; 3],
}

impl MRope {
    pub fn new(cfg: &TextConfig) -> Self {
        let d = cfg.head_dim as f32;
        let theta = cfg.rope_theta as f32;
        let inv_freq =
            (0..cfg.head_dim / 2).map(|k| cfg.inv_freq.round(1.0 / theta.powf((2 * k) as f32 / d))).collect();
        Self { inv_freq, section: cfg.mrope_section }
    }

    /// Frequencies `ω_k`, k = 0..d/2.
    pub fn inv_freq(&self) -> &[f32] {
        &self.inv_freq
    }

    /// The grid axis (0 = t, 1 = h, 2 = w) whose position drives frequency `k`.
    pub fn axis(&self, k: usize) -> usize {
        match k % 3 {
            1 if k < 3 * self.section[1] => 1,
            2 if k < 3 * self.section[2] => 2,
            _ => 0,
        }
    }

    /// `(cos, sin)` `[B, L, d/2]` in f32: angle `f32(pos · ω_k)` (as HF's f32 matmul), its cos
    /// and sin taken in f64 and rounded.
    pub fn cos_sin(&self, index: &RopeIndex, device: &Device) -> Result<(Tensor, Tensor)> {
        let half = self.inv_freq.len();
        let (b, l) = (index.batch(), index.len());
        let mut cos = Vec::with_capacity(b * l * half);
        let mut sin = Vec::with_capacity(b * l * half);
        for bi in 0..b {
            for li in 0..l {
                for (k, &w) in self.inv_freq.iter().enumerate() {
                    let angle = (index.get(self.axis(k), bi, li) as f32 * w) as f64;
                    cos.push(angle.cos() as f32);
                    sin.push(angle.sin() as f32);
                }
            }
        }
        Ok((Tensor::from_vec(cos, (b, l, half), device)?, Tensor::from_vec(sin, (b, l, half), device)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> Config {
        let mut cfg = Config::qwen3_vl_2b();
        (cfg.image_token_id, cfg.video_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id) = (9, 8, 7, 6);
        cfg
    }

    #[test]
    fn image_prompt_positions_by_hand() {
        let cfg = tiny();
        // text a b, vision_start, 2×3 merged image tokens (grid 1×4×6), vision_end, text c
        let ids = vec![vec![1, 2, 7, 9, 9, 9, 9, 9, 9, 6, 3]];
        let idx = RopeIndex::new(&cfg, &ids, None, &[Grid::new(1, 4, 6)]).unwrap();
        let axis = |a: usize| (0..11).map(|l| idx.get(a, 0, l)).collect::<Vec<_>>();
        // text 0,1,2 on all axes; image base 3: t = 3, h = 3 + row, w = 3 + col; then max 5 + 1 = 6, 7
        assert_eq!(axis(0), vec![0, 1, 2, 3, 3, 3, 3, 3, 3, 6, 7]);
        assert_eq!(axis(1), vec![0, 1, 2, 3, 3, 3, 4, 4, 4, 6, 7]);
        assert_eq!(axis(2), vec![0, 1, 2, 3, 4, 5, 3, 4, 5, 6, 7]);
        assert_eq!(idx.rope_deltas(&Device::Cpu).unwrap().to_vec2::<i64>().unwrap(), vec![vec![7 + 1 - 11]]);
    }

    #[test]
    fn padding_text_only_and_errors() {
        let cfg = tiny();
        // left padding: masked slots get 1, the rest count from 0
        let ids = vec![vec![0, 0, 4, 5, 7, 9, 6], vec![1, 2, 3, 4, 7, 9, 6]];
        let mask = vec![vec![false, false, true, true, true, true, true], vec![true; 7]];
        let grids = [Grid::new(1, 2, 2), Grid::new(1, 2, 2)];
        let idx = RopeIndex::new(&cfg, &ids, Some(&mask), &grids).unwrap();
        assert_eq!((0..7).map(|l| idx.get(0, 0, l)).collect::<Vec<_>>(), vec![1, 1, 0, 1, 2, 3, 4]);
        assert_eq!((0..7).map(|l| idx.get(2, 1, l)).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4, 5, 6]);
        assert_eq!(idx.rope_deltas(&Device::Cpu).unwrap().to_vec2::<i64>().unwrap(), vec![vec![-2], vec![0]]);
        let text = RopeIndex::new(&cfg, &[vec![1, 2, 3]], None, &[]).unwrap();
        assert_eq!((0..3).map(|l| text.get(1, 0, l)).collect::<Vec<_>>(), vec![0, 1, 2]);
        // too few image tokens, a grid without an image, video tokens, odd grids
        let short = RopeIndex::new(&cfg, &[vec![7, 9, 9, 6]], None, &[Grid::new(1, 4, 4)]);
        assert!(matches!(short, Err(InputError::ImageTokens { expected: 4, found: 2, .. })));
        assert!(matches!(
            RopeIndex::new(&cfg, &[vec![1]], None, &[Grid::new(1, 2, 2)]),
            Err(InputError::ImageCount { .. })
        ));
        assert!(matches!(RopeIndex::new(&cfg, &[vec![7, 8]], None, &[]), Err(InputError::Video { .. })));
        assert!(matches!(
            RopeIndex::new(&cfg, &[vec![7, 9]], None, &[Grid::new(1, 2, 3)]),
            Err(InputError::Grid { .. })
        ));
    }

    #[test]
    fn interleaving_rule() {
        // real sections [24, 20, 20] over 64 frequencies: h at 1, 4, …, 58; w at 2, 5, …, 59
        let rope = MRope::new(&Config::qwen3_vl_2b().text);
        let axes: Vec<usize> = (0..64).map(|k| rope.axis(k)).collect();
        assert_eq!(axes.iter().filter(|&&a| a == 0).count(), 24);
        assert_eq!(&axes[..7], &[0, 1, 2, 0, 1, 2, 0]);
        assert_eq!(&axes[57..], &[0, 1, 2, 0, 0, 0, 0]);
        // golden sections [4, 2, 2] over 8: t h w t h w t t
        let mut text = Config::qwen3_vl_2b().text;
        (text.head_dim, text.mrope_section) = (16, [4, 2, 2]);
        let rope = MRope::new(&text);
        assert_eq!((0..8).map(|k| rope.axis(k)).collect::<Vec<_>>(), vec![0, 1, 2, 0, 1, 2, 0, 0]);
        assert!((rope.inv_freq()[1] as f64 - 5e6f64.powf(-2.0 / 16.0)).abs() < 1e-7);
        // token with (t, h, w) = (3, 5, 7): angle k = pos_axis(k)·ω_k
        let idx = RopeIndex { batch: 1, len: 1, positions: vec![3, 5, 7], deltas: vec![7] };
        let (cos, sin) = rope.cos_sin(&idx, &Device::Cpu).unwrap();
        let (cos, sin) = (
            cos.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            sin.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        );
        for (k, pos) in [3.0, 5.0, 7.0, 3.0, 5.0, 7.0, 3.0, 3.0].iter().enumerate() {
            let a = pos * 5e6f64.powf(-((2 * k) as f64) / 16.0);
            assert!((cos[k] as f64 - a.cos()).abs() < 1e-6 && (sin[k] as f64 - a.sin()).abs() < 1e-6, "k = {k}");
        }
    }
}
