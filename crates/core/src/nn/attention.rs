//! Scaled dot-product attention with an optional additive mask and a K/V prefix cache.

use candle_core::{DType, Device, Result, Tensor, D};

#[cfg(feature = "cuda")]
use super::fused::{self, Kernel};
use crate::op_times::{self, Op};

/// Keys and values of earlier tokens, `[B, heads, tokens, d]` each (e.g. Fast-WAM's video
/// prefill K/V, read by every action step of a replan).
#[derive(Clone, Debug)]
pub struct KvCache {
    pub k: Tensor,
    pub v: Tensor,
}

impl KvCache {
    /// The same keys and values, each in a buffer of its own: a head view of a `[B, N, H, d]`
    /// buffer is kept as is, any other (v of [`split_qkv`], a view into a fused q/k/v output,
    /// which would keep the whole output alive) is copied into one, viewed as heads.
    pub fn compact(&self) -> Result<Self> {
        let own = |t: &Tensor| -> Result<Tensor> {
            match crate::layout::dense_order(t) {
                Some(_) => Ok(t.clone()),
                None => t.transpose(1, 2)?.contiguous()?.transpose(1, 2),
            }
        };
        Ok(Self { k: own(&self.k)?, v: own(&self.v)? })
    }
}

/// `softmax(q·kᵀ·scale + mask)·v` per head, `q` `[B, H, Nq, d]`, `k`/`v` `[B, H, Nk, d]`.
///
/// `mask` is additive (0 where attending is allowed, −∞ elsewhere), broadcastable to
/// `[B, H, Nq, Nk]`. Logits and softmax are computed in f32 whatever the input dtype.
///
/// On CUDA: bf16 with head dim 32/64/128 and a mask of shape `[Nq, Nk]` (or none) runs the fused
/// flash-attention kernel (the result is a transposed view of `[B, Nq, H, d]`, so
/// [`merge_heads`] is a free reshape); otherwise the logits come from cuBLAS in the input dtype
/// and the fused softmax kernel applies scale and mask in f32.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Tensor> {
    let _p = op_times::scope(Op::Attention, q);
    #[cfg(feature = "cuda")]
    if let Some(o) = fused_attention(q, k, v, mask, scale)? {
        return Ok(o);
    }
    let dtype = q.dtype();
    // (a strided head view, see `split_heads_lazy`, is made dense for the GEMM; a no-op otherwise)
    let k = &k.contiguous()?;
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

/// The mask as a `[Nq, Nk]` f32 matrix with a contiguous last dim, if it is one (leading dims
/// of size 1 are dropped).
#[cfg(feature = "cuda")]
fn mask_2d(mask: Option<&Tensor>, nq: usize, nk: usize) -> Result<Option<Option<Tensor>>> {
    let Some(m) = mask else { return Ok(Some(None)) };
    if m.dtype() != DType::F32 || m.rank() < 2 || m.dims()[..m.rank() - 2].iter().any(|&d| d != 1) {
        return Ok(None);
    }
    let m2 = m.reshape((m.dim(D::Minus2)?, m.dim(D::Minus1)?))?;
    if m2.dims() != [nq, nk] {
        return Ok(None);
    }
    let m2 = if m2.layout().stride()[1] == 1 { m2 } else { m2.contiguous()? };
    Ok(Some(Some(m2)))
}

#[cfg(feature = "cuda")]
fn fused_attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Option<Tensor>> {
    if let Some(o) = fused_joint_attention(&[q], &[k], &[v], mask, scale)? {
        return Ok(Some(o));
    }
    let cuda = q.device().is_cuda() && !(q.track_op() || k.track_op() || v.track_op());
    let same = q.dtype() == k.dtype() && q.dtype() == v.dtype();
    if !(cuda && same && fused::is_enabled(Kernel::Softmax) && fused::kernel_dtype(q.dtype())) || q.rank() != 4 {
        return Ok(None);
    }
    let (nq, nk) = (q.dim(2)?, k.dim(2)?);
    if v.dims() != k.dims() || nq == 0 || nk == 0 {
        return Ok(None);
    }
    let Some(m2) = mask_2d(mask, nq, nk)? else { return Ok(None) };
    let logits = q.contiguous()?.matmul(&k.contiguous()?.t()?)?.contiguous()?;
    let probs = super::cuda_kernels::softmax(&logits, m2.as_ref(), scale as f32)?;
    Ok(Some(probs.matmul(&v.contiguous()?)?))
}

/// The flash kernel over segmented q/k/v, when every segment fits it (bf16, same batch, heads
/// and head dim ∈ `FLASH_HEAD_DIMS`, each k segment shaped as its v segment).
#[cfg(feature = "cuda")]
fn fused_joint_attention(
    q: &[&Tensor],
    k: &[&Tensor],
    v: &[&Tensor],
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Option<Tensor>> {
    use super::cuda_kernels::{FLASH_HEAD_DIMS, MAX_JOINT_SEGMENTS};
    let Some(first) = q.first() else { return Ok(None) };
    let all = || q.iter().chain(k).chain(v);
    let fits = |t: &&Tensor| t.device().is_cuda() && !t.track_op() && t.dtype() == DType::BF16 && t.rank() == 4;
    if !fused::is_enabled(Kernel::FlashAttention)
        || q.len() > MAX_JOINT_SEGMENTS
        || k.is_empty()
        || k.len() > MAX_JOINT_SEGMENTS
        || k.len() != v.len()
        || !all().all(fits)
        || k.iter().zip(v).any(|(k, v)| k.dims() != v.dims())
    {
        return Ok(None);
    }
    let (b, h, _, d) = first.dims4()?;
    if !FLASH_HEAD_DIMS.contains(&d) || all().any(|t| (t.dims()[0], t.dims()[1], t.dims()[3]) != (b, h, d)) {
        return Ok(None);
    }
    let tokens = |ts: &[&Tensor]| ts.iter().map(|t| t.dims()[2]).sum::<usize>();
    let (nq, nk) = (tokens(q), tokens(k));
    if nq == 0 || nk == 0 {
        return Ok(None);
    }
    let Some(m2) = mask_2d(mask, nq, nk)? else { return Ok(None) };
    let unit = |t: &&Tensor| -> Result<Tensor> {
        if t.layout().stride()[3] == 1 {
            Ok((*t).clone())
        } else {
            t.contiguous()
        }
    };
    let units = |ts: &[&Tensor]| ts.iter().map(unit).collect::<Result<Vec<_>>>();
    let (qu, ku, vu) = (units(q)?, units(k)?, units(v)?);
    fn refs(ts: &[Tensor]) -> Vec<&Tensor> {
        ts.iter().collect()
    }
    let o = super::cuda_kernels::flash_attention(&refs(&qu), &refs(&ku), &refs(&vu), m2.as_ref(), scale)?;
    Ok(Some(o))
}

/// [`attention`] of the joint sequences `q = [q₀ ; q₁ ; …]`, `k = [k₀ ; …]`, `v = [v₀ ; …]`
/// (segments concatenated along the token axis; the result covers every query row, in order).
/// On CUDA the fused kernel reads up to 3 segments per operand where they lie, saving the
/// concatenation copies (Fast-WAM's action keys `[K̃_video ; k_a]`, Motus's joint q/k/v of three
/// experts); elsewhere the segments are concatenated and [`attention`] runs.
pub fn joint_attention(
    q: &[&Tensor],
    k: &[&Tensor],
    v: &[&Tensor],
    mask: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    #[cfg(feature = "cuda")]
    if q.len() > 1 || k.len() > 1 {
        let _p = q.first().map(|q| op_times::scope(Op::Attention, q));
        if let Some(o) = fused_joint_attention(q, k, v, mask, scale)? {
            return Ok(o);
        }
    }
    let join = |ts: &[&Tensor]| if ts.len() == 1 { Ok(ts[0].clone()) } else { Tensor::cat(ts, 2) };
    attention(&join(q)?, &join(k)?, &join(v)?, mask, scale)
}

/// Additive mask `[nq, nk]` (f32): 0 where `allowed(i, j)`, −∞ elsewhere.
pub fn additive_mask(nq: usize, nk: usize, device: &Device, allowed: impl Fn(usize, usize) -> bool) -> Result<Tensor> {
    let data: Vec<f32> =
        (0..nq * nk).map(|ij| if allowed(ij / nk, ij % nk) { 0.0 } else { f32::NEG_INFINITY }).collect();
    Tensor::from_vec(data, (nq, nk), device)
}

/// `[B, N, H·d]` → `[B, H, N, d]` (contiguous); head h = channels `[h·d, (h+1)·d)`.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let _p = op_times::scope(Op::Layout, x);
    let (b, n, c) = x.dims3()?;
    if !c.is_multiple_of(heads) {
        candle_core::bail!("split_heads: {c} channels do not split into {heads} heads");
    }
    x.reshape((b, n, heads, c / heads))?.transpose(1, 2)?.contiguous()
}

/// [`split_heads`] without the copy where every consumer reads strides: on CUDA with batch 1 the
/// result is a `[B, H, N, d]` view of the `[B, N, H·d]` buffer (the fused attention and cuBLAS
/// read it as is); everywhere else exactly [`split_heads`] (contiguous).
pub fn split_heads_lazy(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    if x.device().is_cuda() && b == 1 && c.is_multiple_of(heads) && x.is_contiguous() {
        return x.reshape((b, n, heads, c / heads))?.transpose(1, 2);
    }
    split_heads(x, heads)
}

/// The q, k and v column blocks of a fused projection output `y = u·[W_q; W_k; W_v]ᵀ + b`
/// `[B, N, 3·C]`: q and k as `[B, N, C]` views (for [`norm_rope_heads`], which reads them in
/// place on CUDA), v split into `heads` as [`split_heads_lazy`] does (on CUDA with batch 1 a
/// `[B, H, N, d]` view into `y`, elsewhere contiguous).
pub fn split_qkv(y: &Tensor, heads: usize) -> Result<(Tensor, Tensor, Tensor)> {
    let c = y.dim(2)? / 3;
    Ok((y.narrow(2, 0, c)?, y.narrow(2, c, c)?, column_heads(y, 3, 2, heads)?))
}

/// Column block `index` of `parts` equal blocks of `y` `[B, N, parts·C]`, split into `heads`
/// as [`split_heads_lazy`] does: on CUDA with batch 1 a `[B, H, N, d]` view into `y`,
/// elsewhere contiguous.
pub fn column_heads(y: &Tensor, parts: usize, index: usize, heads: usize) -> Result<Tensor> {
    let (b, n, width) = y.dims3()?;
    if index >= parts || !width.is_multiple_of(parts * heads) {
        candle_core::bail!("column_heads: block {index} of {parts} of {width} channels in {heads} heads");
    }
    let c = width / parts;
    if y.device().is_cuda() && b == 1 && y.is_contiguous() {
        return y.reshape((b, n, parts, heads, c / heads))?.narrow(2, index, 1)?.squeeze(2)?.transpose(1, 2);
    }
    split_heads(&y.narrow(2, index * c, c)?, heads)
}

/// The q/k path of the DiT attentions: `[B, N, H·d]` → heads `[B, H, N, d]` of `RMS(x)` (per
/// head when `norm` has d weights, across all heads when it has H·d), rotated by `rope` (f32
/// math) when given.
///
/// CPU: exactly the models' composition — per head: `split_heads` → `norm` → `rope.apply_f32`;
/// across heads: `norm` → `split_heads` → `rope.apply_f32`. CUDA (d ∈ {32, 64, 128, 256},
/// H ≤ 32): one fused kernel, no copies; with batch 1 the result is a view (see
/// [`split_heads_lazy`]).
pub fn norm_rope_heads(
    x: &Tensor,
    heads: usize,
    norm: &super::RmsNorm,
    rope: Option<&super::RopeTable>,
) -> Result<Tensor> {
    let (_b, _n, c) = x.dims3()?;
    #[cfg(feature = "cuda")]
    let (b, n) = (_b, _n);
    if !c.is_multiple_of(heads) {
        candle_core::bail!("norm_rope_heads: {c} channels do not split into {heads} heads");
    }
    let d = c / heads;
    let w_len = norm.weight().elem_count();
    if w_len != d && w_len != c {
        candle_core::bail!("norm_rope_heads: norm weight of {w_len} for {heads} heads of {d}");
    }
    #[cfg(feature = "cuda")]
    {
        let dtypes_ok = matches!(
            (x.dtype(), norm.weight().dtype()),
            (DType::F32, DType::F32) | (DType::BF16, DType::F32) | (DType::BF16, DType::BF16)
        );
        let rope_ok = rope.is_none_or(|r| r.cos().dtype() == DType::F32 && r.angles().dims() == [n, d / 2]);
        if fused::applies(Kernel::RmsNorm, x)
            && (rope.is_none() || fused::is_enabled(Kernel::Rope))
            && dtypes_ok
            && rope_ok
            && matches!(d, 32 | 64 | 128 | 256)
            && heads <= 32
        {
            let _p = op_times::scope(Op::Norm, x);
            let tables = match rope {
                Some(r) => {
                    Some((r.cos().contiguous()?, r.sin().contiguous()?, r.pairing() == super::RopePairing::Interleaved))
                }
                None => None,
            };
            // a column block of a fused q/k/v output is read where it lies
            let x = if crate::layout::row_stride(x).is_some() { x.clone() } else { x.contiguous()? };
            let y = super::cuda_kernels::qk_norm_rope(
                &x,
                heads,
                &norm.weight().contiguous()?,
                norm.eps(),
                tables.as_ref().map(|(c, s, i)| (c, s, *i)),
            )?;
            let y = y.reshape((b, n, heads, d))?.transpose(1, 2)?;
            return if b == 1 { Ok(y) } else { y.contiguous() };
        }
    }
    let h = if w_len == d {
        candle_core::Module::forward(norm, &split_heads(x, heads)?)?
    } else {
        split_heads(&candle_core::Module::forward(norm, x)?, heads)?
    };
    match rope {
        Some(r) => r.apply_f32(&h),
        None => Ok(h),
    }
}

/// `[B, H, N, d]` → `[B, N, H·d]`.
pub fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let _p = op_times::scope(Op::Layout, x);
    let (b, h, n, d) = x.dims4()?;
    x.transpose(1, 2)?.reshape((b, n, h * d))
}

/// How many key splits a flash launch of `blocks` blocks over `key_tiles` key tiles gets on a
/// GPU with `sms` multiprocessors, and the key tiles per split: a grid that fills at least half
/// the GPU is not split; otherwise the keys are spread over up to 2 blocks per multiprocessor
/// (blocks × splits ≤ 2·`sms`; a flash block is small enough for several per SM), every split
/// non-empty. `(1, key_tiles)` means no split (splitting grids of one block per SM as well is
/// slower: the merge costs more than the occupancy gains, e.g. at Fast-WAM's video attention).
#[cfg(any(feature = "cuda", test))]
pub(crate) fn key_splits(blocks: usize, key_tiles: usize, sms: usize) -> (usize, usize) {
    if key_tiles < 2 || 2 * blocks > sms {
        return (1, key_tiles);
    }
    let target = (2 * sms / blocks.max(1)).clamp(1, key_tiles);
    let tiles = key_tiles.div_ceil(target);
    (key_tiles.div_ceil(tiles), tiles)
}

#[cfg(test)]
mod tests {
    #[test]
    fn split_qkv_and_column_heads_are_the_blocks_split_into_heads() {
        use super::*;
        use candle_core::Device;
        let (b, n, heads, d) = (2, 5, 3, 4);
        let c = heads * d;
        let y = Tensor::arange(0f32, (b * n * 3 * c) as f32, &Device::Cpu).unwrap().reshape((b, n, 3 * c)).unwrap();
        let (q, k, v) = split_qkv(&y, heads).unwrap();
        let block = |i: usize| y.narrow(2, i * c, c).unwrap();
        let same = |a: &Tensor, e: &Tensor| {
            assert_eq!(a.dims(), e.dims());
            assert_eq!(
                a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                e.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            );
        };
        same(&q, &block(0));
        same(&k, &block(1));
        same(&v, &split_heads(&block(2), heads).unwrap());
        // q and k are read in place: rows 3C apart
        assert_eq!(crate::layout::row_stride(&q), Some(3 * c));
        same(&column_heads(&y, 3, 1, heads).unwrap(), &split_heads(&block(1), heads).unwrap());
        let e = column_heads(&y, 3, 3, heads).unwrap_err().to_string();
        assert!(e.contains("block 3 of 3"), "{e}");
        assert!(split_qkv(&y.narrow(2, 0, 3 * c - 3).unwrap(), heads).is_err());
        // a compacted cache holds the same values
        let kv = KvCache { k: split_heads(&block(1), heads).unwrap(), v: v.clone() }.compact().unwrap();
        same(&kv.v, &v);
        same(&kv.k, &split_heads(&block(1), heads).unwrap());
        // a view with gaps (a column block) gets a buffer of its own
        let gapped = KvCache { k: block(2), v: block(2) }.compact().unwrap();
        assert!(crate::layout::dense_order(&block(2)).is_none());
        assert!(crate::layout::dense_order(&gapped.v).is_some());
        same(&gapped.v, &block(2));
    }

    #[test]
    fn key_splits_fill_small_grids_and_leave_large_ones() {
        use super::key_splits;
        // Fast-WAM action self-attention on an H100: 24 heads x 1 query block, 326 keys = 6 tiles
        assert_eq!(key_splits(24, 6, 132), (6, 1));
        // its cross-attention: 129 text keys = 3 tiles
        assert_eq!(key_splits(24, 3, 132), (3, 1));
        // 60 blocks: 4 splits wanted, 2 tiles each, so 3 non-empty splits
        assert_eq!(key_splits(60, 6, 132), (3, 2));
        // a grid filling half the GPU (Fast-WAM's video attention: 24 heads x 5 query blocks),
        // or a single key tile, is not split
        assert_eq!(key_splits(120, 5, 132), (1, 5));
        assert_eq!(key_splits(8, 1, 132), (1, 1));
        // every split is non-empty and together they cover the keys exactly once
        for blocks in 1..=66 {
            for key_tiles in 1..=40 {
                let (splits, tiles) = key_splits(blocks, key_tiles, 132);
                assert!(splits >= 1 && (splits - 1) * tiles < key_tiles && splits * tiles >= key_tiles);
                assert!(splits == 1 || blocks * splits <= 264, "{blocks} blocks x {splits} splits");
            }
        }
    }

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
    fn masked_joint_attention_matches_reference() {
        let (q, k, v) = (rows(3, 4, 0.7), rows(5, 4, 1.3), rows(5, 4, 0.4));
        let allowed = |i: usize, j: usize| !(i == 0 && j >= 2); // query 0 sees only keys 0..2
        let want = reference(&q, &k, &v, allowed, 0.5);
        let mask = additive_mask(3, 5, &Device::Cpu, allowed).unwrap();
        // keys 0..2 come from a cache, 2..5 are new; the queries in two segments
        let cache = KvCache { k: tensor(&k[..2]), v: tensor(&v[..2]) };
        let (new_k, new_v) = (tensor(&k[2..]), tensor(&v[2..]));
        let (q0, q1) = (tensor(&q[..1]), tensor(&q[1..]));
        let got = joint_attention(&[&q0, &q1], &[&cache.k, &new_k], &[&cache.v, &new_v], Some(&mask), 0.5).unwrap();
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
