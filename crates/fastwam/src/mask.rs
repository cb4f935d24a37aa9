//! Attention masks of IDM inference (spec §4.1, §4.3): boolean `u8` (1 = may attend) for
//! inspection, additive f32 (0 / −∞) for the attention itself.

use candle_core::{Device, Result, Tensor};
use wamachine_core::nn::attention::additive_mask;

/// `first_frame_causal` (spec §4.1): a query of latent frame 0 (the first `per_frame` tokens)
/// attends only to keys of frame 0; every other query attends to all keys.
pub fn first_frame_causal(per_frame: usize) -> impl Fn(usize, usize) -> bool {
    move |query, key| query >= per_frame || key < per_frame
}

/// The video self-attention mask `[S, S]` (u8) for `tokens` video tokens, `per_frame` per frame.
pub fn video_mask(tokens: usize, per_frame: usize, device: &Device) -> Result<Tensor> {
    bool_mask(tokens, tokens, device, first_frame_causal(per_frame))
}

/// The additive form of [`video_mask`], or `None` when nothing is masked (a single frame).
pub fn video_additive_mask(tokens: usize, per_frame: usize, device: &Device) -> Result<Option<Tensor>> {
    if per_frame >= tokens {
        return Ok(None);
    }
    additive_mask(tokens, tokens, device, first_frame_causal(per_frame)).map(Some)
}

/// The action-query rows of the IDM mask `[S_a, S_v + S_a]` (u8) over `[prefill video keys ;
/// action keys]`: all true (spec §4.3, IDM inference), so the action attention runs unmasked.
pub fn action_mask(video_tokens: usize, action_tokens: usize, device: &Device) -> Result<Tensor> {
    bool_mask(action_tokens, video_tokens + action_tokens, device, |_, _| true)
}

fn bool_mask(nq: usize, nk: usize, device: &Device, allowed: impl Fn(usize, usize) -> bool) -> Result<Tensor> {
    let data: Vec<u8> = (0..nq * nk).map(|ij| u8::from(allowed(ij / nk, ij % nk))).collect();
    Tensor::from_vec(data, (nq, nk), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_frame_is_causal() {
        let m = video_mask(6, 2, &Device::Cpu).unwrap().to_vec2::<u8>().unwrap();
        assert_eq!(m[0], vec![1, 1, 0, 0, 0, 0]);
        assert_eq!(m[1], vec![1, 1, 0, 0, 0, 0]);
        for row in &m[2..] {
            assert_eq!(row, &vec![1; 6]);
        }
        let add = video_additive_mask(6, 2, &Device::Cpu).unwrap().unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(add[1][2], f32::NEG_INFINITY);
        assert_eq!(add[2][0], 0.0);
        assert!(video_additive_mask(4, 4, &Device::Cpu).unwrap().is_none());
        assert_eq!(action_mask(3, 2, &Device::Cpu).unwrap().dims(), &[2, 5]);
    }
}
