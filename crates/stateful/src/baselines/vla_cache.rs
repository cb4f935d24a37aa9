//! VLA-Cache — adaptive token caching (Xu et al. 2025, "VLA-Cache: Towards Efficient
//! Vision-Language-Action Model via Adaptive Token Caching in Robotic Manipulation"; official
//! code `siyuhsu/vla-cache`), as a mode of the engine.
//!
//! Token selection at each replan, against the previous replan's observation:
//! 1. **static**: the cosine similarity of each observation patch (the pixels under one token)
//!    with the same patch of the previous observation is at least `similarity` (official
//!    `find_static_patches`, threshold 0.996);
//! 2. **task-relevant**: the attention the action tokens paid to the token at the relevance
//!    layer of the previous replan's last step, min-max normalized over the observation
//!    tokens, exceeds `relevance` (official: the top text-to-vision attention patches of layer
//!    15 are evicted);
//! 3. **reused** = static and not relevant, the first ⌈strength·n⌉ of them by similarity.
//!
//! A reused token's hidden state at the output of every layer from `⌊start_fraction·L⌋` on,
//! at every denoising step, is the one it had at the same layer and step of the previous replan
//! (so the keys and values it offers the other tokens are the cached ones); the other tokens
//! are computed.

use serde::{Deserialize, Serialize};

/// `[profile.baselines.vla_cache]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlaCacheProfile {
    /// Minimum cosine similarity of a static patch.
    pub similarity: f64,
    /// Relevance threshold on the min-max normalized attention score.
    pub relevance: f64,
    /// Cache strength: the fraction of the reusable tokens reused (1: all).
    pub strength: f64,
    /// First layer with reuse: ⌊start_fraction·L⌋ (official: layer 2 of 32).
    pub start_fraction: f64,
    /// The layer whose attention scores relevance: ⌊relevance_layer_fraction·L⌋ (official:
    /// layer 15 of 32).
    pub relevance_layer_fraction: f64,
}

impl VlaCacheProfile {
    /// `⌊fraction·L⌋`, at most `L − 1`.
    pub fn layer(fraction: f64, layers: usize) -> usize {
        ((fraction * layers as f64).floor() as usize).min(layers.saturating_sub(1))
    }
}

/// Cosine similarity of every patch of two `[C, H, W]` images on a `grid = (rows, cols)` of
/// patches (row-major patch order), `‖a‖·‖b‖ + 1e-8` in the denominator (as the official).
pub fn patch_similarity(
    previous: &[f32],
    current: &[f32],
    (c, h, w): (usize, usize, usize),
    grid: (usize, usize),
) -> Vec<f64> {
    let (gr, gc) = grid;
    let (ph, pw) = (h / gr, w / gc);
    let mut out = Vec::with_capacity(gr * gc);
    for pr in 0..gr {
        for pc in 0..gc {
            let (mut dot, mut na, mut nb) = (0f64, 0f64, 0f64);
            for ch in 0..c {
                for y in pr * ph..(pr + 1) * ph {
                    for x in pc * pw..(pc + 1) * pw {
                        let i = (ch * h + y) * w + x;
                        let (a, b) = (f64::from(previous[i]), f64::from(current[i]));
                        dot += a * b;
                        na += a * a;
                        nb += b * b;
                    }
                }
            }
            out.push(dot / (na.sqrt() * nb.sqrt() + 1e-8));
        }
    }
    out
}

/// The reused tokens among `n = similarity.len()` candidates: static (`similarity ≥ τ_s`),
/// not relevant (`(r_i − min r)/(max r − min r) ≤ τ_r`; every token when no relevance is known
/// or all scores are equal), the first `⌈strength·count⌉` of them by decreasing similarity.
/// Returns indices.
pub fn reused_tokens(similarity: &[f64], relevance: Option<&[f64]>, profile: &VlaCacheProfile) -> Vec<usize> {
    let relevant = |i: usize| match relevance {
        Some(r) => {
            let lo = r.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = r.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            hi > lo && (r[i] - lo) / (hi - lo) > profile.relevance
        }
        None => false,
    };
    let mut candidates: Vec<usize> =
        (0..similarity.len()).filter(|&i| similarity[i] >= profile.similarity && !relevant(i)).collect();
    candidates.sort_by(|&a, &b| similarity[b].total_cmp(&similarity[a]).then(a.cmp(&b)));
    let keep = (profile.strength.clamp(0.0, 1.0) * candidates.len() as f64).ceil() as usize;
    candidates.truncate(keep);
    candidates.sort_unstable();
    candidates
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile() -> VlaCacheProfile {
        VlaCacheProfile {
            similarity: 0.996,
            relevance: 0.5,
            strength: 1.0,
            start_fraction: 0.0,
            relevance_layer_fraction: 0.5,
        }
    }

    #[test]
    fn a_changed_patch_is_not_static() {
        // 1 channel, 2×4 image, 1×2 patches of 2×2: the right patch changes
        let prev = [1f32, 1., 1., 1., 1., 1., 1., 1.];
        let cur = [1f32, 1., 1., 0., 1., 1., 0., 1.];
        let s = patch_similarity(&prev, &cur, (1, 2, 4), (1, 2));
        assert!((s[0] - 1.0).abs() < 1e-6);
        assert!((s[1] - 2.0 / (2.0 * 2f64.sqrt())).abs() < 1e-6, "{s:?}");
    }

    #[test]
    fn static_irrelevant_tokens_are_reused() {
        let sim = [1.0, 0.999, 0.99, 1.0, 0.998];
        // token 2 changed; 3 and 4 are relevant (1 and 0.625 of the maximum), token 0 sits at
        // exactly half of it and stays reusable
        let rel = [0.4, 0.1, 0.0, 0.8, 0.5];
        assert_eq!(reused_tokens(&sim, Some(&rel), &profile()), vec![0, 1]);
        assert_eq!(reused_tokens(&sim, None, &profile()), vec![0, 1, 3, 4]);
        // only the spread of the scores matters (min-max): shifted scores select the same
        let shifted: Vec<f64> = rel.iter().map(|r| r + 1.0).collect();
        assert_eq!(reused_tokens(&sim, Some(&shifted), &profile()), vec![0, 1]);
        assert_eq!(reused_tokens(&sim, Some(&[0.3; 5]), &profile()), vec![0, 1, 3, 4], "equal scores: none relevant");
        // half strength keeps the most similar ones
        let half = VlaCacheProfile { strength: 0.5, ..profile() };
        assert_eq!(reused_tokens(&sim, Some(&rel), &half), vec![0]);
        assert_eq!(reused_tokens(&sim, None, &half), vec![0, 3]);
        assert_eq!(VlaCacheProfile::layer(0.0625, 32), 2);
        assert_eq!(VlaCacheProfile::layer(0.5, 8), 4);
    }
}
