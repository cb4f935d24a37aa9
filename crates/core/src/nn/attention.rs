//! Scaled dot-product attention with an optional additive mask and a K/V prefix cache.

use candle_core::{DType, Device, Result, Tensor, D};

/// Keys and values of earlier tokens, `[B, heads, tokens, d]` each (e.g. Fast-WAM's video
/// prefill K/V, read by every action step of a replan).
#[derive(Clone, Debug)]
pub struct KvCache {
    pub k: Tensor,
    pub v: Tensor,
}

impl KvCache {
    /// Keys/values of the cache followed by `k`, `v` (concatenated along the token axis).
    pub fn extend(&self, k: &Tensor, v: &Tensor) -> Result<(Tensor, Tensor)> {
        Ok((Tensor::cat(&[&self.k, k], 2)?, Tensor::cat(&[&self.v, v], 2)?))
    }
}

/// `softmax(q·kᵀ·scale + mask)·v` per head, `q` `[B, H, Nq, d]`, `k`/`v` `[B, H, Nk, d]`.
///
/// `mask` is additive (0 where attending is allowed, −∞ elsewhere), broadcastable to
/// `[B, H, Nq, Nk]`. Logits and softmax are computed in f32 whatever the input dtype.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Tensor> {
    let dtype = q.dtype();
    let logits = (q * scale)?.matmul(&k.t()?)?.to_dtype(DType::F32)?;
    let logits = match mask {
        Some(m) => logits.broadcast_add(&m.to_dtype(DType::F32)?)?,
        None => logits,
    };
    // Fused softmax for inference; the composed (differentiable) form when gradients are tracked.
    let probs = if logits.track_op() {
        candle_nn::ops::softmax(&logits, D::Minus1)?
    } else {
        candle_nn::ops::softmax_last_dim(&logits)?
    };
    let probs = probs.to_dtype(dtype)?;
    probs.matmul(&v.contiguous()?)
}

/// Additive mask `[nq, nk]` (f32): 0 where `allowed(i, j)`, −∞ elsewhere.
pub fn additive_mask(nq: usize, nk: usize, device: &Device, allowed: impl Fn(usize, usize) -> bool) -> Result<Tensor> {
    let data: Vec<f32> =
        (0..nq * nk).map(|ij| if allowed(ij / nk, ij % nk) { 0.0 } else { f32::NEG_INFINITY }).collect();
    Tensor::from_vec(data, (nq, nk), device)
}

/// `[B, N, H·d]` → `[B, H, N, d]` (contiguous); head h = channels `[h·d, (h+1)·d)`.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    if !c.is_multiple_of(heads) {
        candle_core::bail!("split_heads: {c} channels do not split into {heads} heads");
    }
    x.reshape((b, n, heads, c / heads))?.transpose(1, 2)?.contiguous()
}

/// `[B, H, N, d]` → `[B, N, H·d]`.
pub fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = x.dims4()?;
    x.transpose(1, 2)?.reshape((b, n, h * d))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(
        q: &[Vec<f64>],
        k: &[Vec<f64>],
        v: &[Vec<f64>],
        allowed: impl Fn(usize, usize) -> bool,
        scale: f64,
    ) -> Vec<Vec<f64>> {
        q.iter()
            .enumerate()
            .map(|(i, qi)| {
                let logits: Vec<f64> = k
                    .iter()
                    .enumerate()
                    .map(|(j, kj)| {
                        if allowed(i, j) {
                            scale * qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f64>()
                        } else {
                            f64::NEG_INFINITY
                        }
                    })
                    .collect();
                let m = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let w: Vec<f64> = logits.iter().map(|l| (l - m).exp()).collect();
                let z: f64 = w.iter().sum();
                (0..v[0].len()).map(|c| w.iter().zip(v).map(|(wj, vj)| wj * vj[c]).sum::<f64>() / z).collect()
            })
            .collect()
    }

    fn rows(n: usize, d: usize, seed: f64) -> Vec<Vec<f64>> {
        (0..n).map(|i| (0..d).map(|c| ((i * d + c) as f64 * seed).sin()).collect()).collect()
    }

    fn tensor(r: &[Vec<f64>]) -> Tensor {
        let (n, d) = (r.len(), r[0].len());
        Tensor::from_vec(r.concat(), (1, 1, n, d), &Device::Cpu).unwrap()
    }

    #[test]
    fn masked_attention_with_cache_matches_reference() {
        let (q, k, v) = (rows(3, 4, 0.7), rows(5, 4, 1.3), rows(5, 4, 0.4));
        let allowed = |i: usize, j: usize| !(i == 0 && j >= 2); // query 0 sees only keys 0..2
        let want = reference(&q, &k, &v, allowed, 0.5);
        let mask = additive_mask(3, 5, &Device::Cpu, allowed).unwrap();
        // keys 0..2 come from a cache, 2..5 are new
        let cache = KvCache { k: tensor(&k[..2]), v: tensor(&v[..2]) };
        let (kk, vv) = cache.extend(&tensor(&k[2..]), &tensor(&v[2..])).unwrap();
        let got = attention(&tensor(&q), &kk, &vv, Some(&mask), 0.5).unwrap();
        let got = got.squeeze(0).unwrap().squeeze(0).unwrap().to_vec2::<f64>().unwrap();
        for (g, w) in got.iter().zip(&want) {
            for (a, b) in g.iter().zip(w) {
                assert!((a - b).abs() < 1e-6, "{a} vs {b}");
            }
        }
    }

    #[test]
    fn gradients_flow_through_attention_rope_and_rms() {
        use crate::nn::{RmsNorm, RopeAxis, RopeFreqs, RopePairing, RopeTable};
        use candle_core::{Module, Var};
        let x = Var::from_tensor(&tensor(&rows(3, 4, 0.9))).unwrap();
        let g = Var::from_tensor(&Tensor::new(&[1f64, 1.5, 0.5, 2.0], &Device::Cpu).unwrap()).unwrap();
        for pairing in [RopePairing::Halves, RopePairing::Interleaved] {
            let table = RopeTable::positions_1d(
                RopeAxis { pairs: 2, theta: 100.0 },
                &[0.0, 1.0, 2.0],
                RopeFreqs::F64,
                pairing,
                &Device::Cpu,
            )
            .unwrap();
            let h = RmsNorm::from_weight(g.as_tensor().clone(), 1e-6).forward(x.as_tensor()).unwrap();
            let q = table.apply(&h).unwrap();
            let y = attention(&q, &q, &h, None, 0.5).unwrap().sum_all().unwrap();
            let grads = y.backward().unwrap();
            let gx = grads.get(x.as_tensor()).expect("grad of x").abs().unwrap().sum_all().unwrap();
            let gg = grads.get(g.as_tensor()).expect("grad of the norm weight").abs().unwrap().sum_all().unwrap();
            assert!(gx.to_scalar::<f64>().unwrap() > 0.0 && gg.to_scalar::<f64>().unwrap() > 0.0);
        }
    }

    #[test]
    fn head_split_roundtrip() {
        let x = Tensor::arange(0f32, 24., &Device::Cpu).unwrap().reshape((1, 2, 12)).unwrap();
        let h = split_heads(&x, 3).unwrap();
        assert_eq!(h.dims(), &[1, 3, 2, 4]);
        // head 1 of token 1 = channels 4..8 of token 1 = 16..20
        assert_eq!(
            h.get(0).unwrap().get(1).unwrap().get(1).unwrap().to_vec1::<f32>().unwrap(),
            vec![16., 17., 18., 19.]
        );
        assert_eq!(merge_heads(&h).unwrap().to_vec3::<f32>().unwrap(), x.to_vec3::<f32>().unwrap());
        assert!(split_heads(&x, 5).is_err());
    }
}
