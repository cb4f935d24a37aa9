//! `blocks.{l}` (Fast-WAM spec §3, Motus spec §5): modulated self-attention with RMS-normed,
//! RoPE'd q/k, affine-norm cross-attention to the context (no gate, no RoPE), modulated
//! GELU-tanh FFN.
//!
//! Precision: LayerNorm statistics, modulation, gates and the residual stream in f32; RMSNorm
//! accumulates in f32; RoPE rotates in f32 with f64-derived tables; the matmuls and attention
//! run in the compute dtype (logits and softmax in f32).

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::{grouped, modulation_rows, row_groups, ungrouped, Attention};
use crate::nn::{gated_add, layer_norm_modulate_to, residual_add, Activation, KvCache, LayerNorm, Linear, RopeTable};

/// Widths of one expert's blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockDims {
    /// Residual width D.
    pub dim: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub ffn_dim: usize,
}

impl BlockDims {
    /// Attention width A = heads × head_dim.
    pub fn attn_dim(&self) -> usize {
        self.heads * self.head_dim
    }
}

/// `ffn`: `FFN(z) = Linear₂(GELU_tanh(Linear₀(z)))`, keys `0` and `2` (bias and activation of
/// `Linear₀` fused on CUDA).
#[derive(Clone, Debug)]
pub struct Ffn {
    fc0: Linear,
    fc2: Linear,
}

impl Ffn {
    pub fn new(dim: usize, ffn_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc0: Linear::new(dim, ffn_dim, vb.pp("0"))?, fc2: Linear::new(ffn_dim, dim, vb.pp("2"))? })
    }

    /// The compute dtype (of the weights).
    pub fn dtype(&self) -> DType {
        self.fc0.dtype()
    }
}

impl Module for Ffn {
    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc0.forward_act(z, Activation::GeluTanh)?)
    }
}

/// The six modulation rows of a block for G token groups, `(s₁, c₁, g₁, s₂, c₂, g₂) = M + m`
/// (f32): shift, scale and gate of the attention and of the FFN. A stream `h` `[B, S, D]` is
/// read as G groups of S/G consecutive tokens, group g modulated by row g.
#[derive(Clone, Debug)]
pub struct Modulation {
    /// `[G, 1, D]` each.
    rows: Vec<Tensor>,
}

impl Modulation {
    /// `M + m` for a table `M` `[6, D]` and time rows `m` `[G, 6, D]` (shared by the batch) or
    /// `[B, G, 6, D]` (per sample: training at one timestep per sample).
    pub fn new(table: &Tensor, t_mod: &Tensor) -> Result<Self> {
        if table.dims2()?.0 != 6 {
            candle_core::bail!("a block modulation table is [6, D], not {:?}", table.dims());
        }
        Ok(Self { rows: modulation_rows(table, t_mod)? })
    }

    fn groups(&self) -> Result<usize> {
        row_groups(&self.rows[0])
    }

    /// `LN(h)·(1 + c) + s` of `h` `[B, S, D]`, in `dtype` (the GEMM input of the sub-layer).
    fn modulated(&self, h: &Tensor, shift: usize, eps: f64, dtype: DType) -> Result<Tensor> {
        let (s, c) = (&self.rows[shift], &self.rows[shift + 1]);
        ungrouped(&layer_norm_modulate_to(&grouped(h, self.groups()?)?, s, c, eps, dtype)?)
    }

    /// `h + g·y`, `y` cast to `h`'s dtype.
    fn gated(&self, h: &Tensor, gate: usize, y: &Tensor) -> Result<Tensor> {
        let groups = self.groups()?;
        ungrouped(&gated_add(&grouped(h, groups)?, &self.rows[gate], &grouped(y, groups)?)?)
    }

    /// The attention input `u = LN(h)·(1 + c₁) + s₁` in `dtype`.
    pub fn attn_input(&self, h: &Tensor, eps: f64, dtype: DType) -> Result<Tensor> {
        self.modulated(h, 0, eps, dtype)
    }

    /// The attention residual `h + g₁·y`.
    pub fn attn_residual(&self, h: &Tensor, y: &Tensor) -> Result<Tensor> {
        self.gated(h, 2, y)
    }

    /// The FFN sub-layer `h + g₂·FFN(LN(h)·(1 + c₂) + s₂)`.
    pub fn ffn_residual(&self, h: &Tensor, ffn: &Ffn, eps: f64) -> Result<Tensor> {
        let f = ffn.forward(&self.modulated(h, 3, eps, ffn.dtype())?)?;
        self.gated(h, 5, &f)
    }
}

/// `blocks.{l}`: the modulation table `M` plus the four sub-modules.
#[derive(Clone, Debug)]
pub struct Block {
    /// `M` as `[6, D]`, f32.
    modulation: Tensor,
    self_attn: Attention,
    cross_attn: Attention,
    /// Affine LayerNorm before the cross-attention, f32.
    norm3: LayerNorm,
    ffn: Ffn,
    eps: f64,
}

impl Block {
    pub fn new(dims: &BlockDims, eps: f64, vb: VarBuilder) -> Result<Self> {
        let modulation = vb.to_dtype(DType::F32).get((1, 6, dims.dim), "modulation")?.reshape((6, dims.dim))?;
        Ok(Self {
            modulation,
            self_attn: Attention::new(dims, eps, vb.pp("self_attn"))?,
            cross_attn: Attention::new(dims, eps, vb.pp("cross_attn"))?,
            norm3: LayerNorm::new(dims.dim, eps, vb.pp("norm3").to_dtype(DType::F32))?,
            ffn: Ffn::new(dims.dim, dims.ffn_dim, vb.pp("ffn"))?,
            eps,
        })
    }

    pub fn self_attn(&self) -> &Attention {
        &self.self_attn
    }

    pub fn cross_attn(&self) -> &Attention {
        &self.cross_attn
    }

    pub fn ffn(&self) -> &Ffn {
        &self.ffn
    }

    /// `(s₁, c₁, g₁, s₂, c₂, g₂) = M + m` for the time rows `t_mod` `[G, 6, D]`.
    pub fn modulation(&self, t_mod: &Tensor) -> Result<Modulation> {
        Modulation::new(&self.modulation, t_mod)
    }

    /// The cross-attention input `norm3(h)` in the cross-attention's compute dtype.
    pub fn cross_input(&self, h: &Tensor) -> Result<Tensor> {
        self.norm3.forward_to(h, self.cross_attn.dtype())
    }

    /// The keys/values this block's self-attention contributes (`k̃`, `v`), without the rest of
    /// the block: what a prefill needs from the last layer.
    pub fn self_kv(&self, h: &Tensor, t_mod: &Tensor, rope: &RopeTable) -> Result<KvCache> {
        let u = self.modulation(t_mod)?.attn_input(h, self.eps, self.self_attn.dtype())?;
        Ok(self.self_attn.qkv(&u, rope)?.1)
    }

    /// `h_{ℓ+1} = Block_ℓ(h_ℓ)` and this block's own `(k̃, v)`.
    ///
    /// `h [B, S, D]` (f32); `t_mod [G, 6, D]` one modulation row per group of S/G consecutive
    /// tokens; `mask` additive over the keys `[prefix ; own]`; `prefix` the keys/values of
    /// other tokens of the same layer, attended before the block's own (Fast-WAM's action
    /// expert reads the video prefill); `context` the cross-attention keys/values.
    pub fn forward(
        &self,
        h: &Tensor,
        t_mod: &Tensor,
        rope: &RopeTable,
        mask: Option<&Tensor>,
        prefix: Option<&KvCache>,
        context: &KvCache,
    ) -> Result<(Tensor, KvCache)> {
        let m = self.modulation(t_mod)?;
        // self / joint attention
        let u = m.attn_input(h, self.eps, self.self_attn.dtype())?;
        let (q, own) = self.self_attn.qkv(&u, rope)?;
        let y = match prefix {
            Some(cache) => self.self_attn.attend_after(&q, cache, &own, mask)?,
            None => self.self_attn.attend(&q, &own.k, &own.v, mask)?,
        };
        let h = m.attn_residual(h, &y)?;
        // cross-attention, no gate
        let h = residual_add(&h, &self.cross_attn.forward(&self.cross_input(&h)?, context)?)?;
        let h = m.ffn_residual(&h, &self.ffn, self.eps)?;
        Ok((h, own))
    }
}

#[cfg(test)]
mod tests {
    //! The block against a plain f64 implementation of spec §3, written with loops.
    use super::*;
    use crate::nn::{merge_heads, split_heads, RopeAxis, RopeFreqs, RopePairing};
    use candle_core::Device;
    use std::collections::HashMap;

    type M = Vec<Vec<f64>>;

    fn lin(x: &M, w: &M, b: &[f64]) -> M {
        x.iter()
            .map(|r| w.iter().zip(b).map(|(wr, bi)| bi + wr.iter().zip(r).map(|(a, c)| a * c).sum::<f64>()).collect())
            .collect()
    }
    fn ln(x: &[f64], eps: f64) -> Vec<f64> {
        let n = x.len() as f64;
        let mean = x.iter().sum::<f64>() / n;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        x.iter().map(|v| (v - mean) / (var + eps).sqrt()).collect()
    }
    fn rms(x: &[f64], g: &[f64], eps: f64) -> Vec<f64> {
        let r = (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64 + eps).sqrt();
        x.iter().zip(g).map(|(v, g)| v / r * g).collect()
    }
    fn rope(x: &[f64], angles: &[f64], heads: usize) -> Vec<f64> {
        let d = x.len() / heads;
        let mut y = x.to_vec();
        for h in 0..heads {
            for (j, phi) in angles.iter().enumerate() {
                let (a, b) = (x[h * d + 2 * j], x[h * d + 2 * j + 1]);
                y[h * d + 2 * j] = a * phi.cos() - b * phi.sin();
                y[h * d + 2 * j + 1] = a * phi.sin() + b * phi.cos();
            }
        }
        y
    }
    fn mha(q: &M, k: &M, v: &M, heads: usize, allowed: impl Fn(usize, usize) -> bool) -> M {
        let d = q[0].len() / heads;
        q.iter()
            .enumerate()
            .map(|(i, qi)| {
                let mut out = vec![0.0; qi.len()];
                for h in 0..heads {
                    let r = h * d..(h + 1) * d;
                    let logits: Vec<f64> = k
                        .iter()
                        .enumerate()
                        .map(|(j, kj)| {
                            if allowed(i, j) {
                                qi[r.clone()].iter().zip(&kj[r.clone()]).map(|(a, b)| a * b).sum::<f64>()
                                    / (d as f64).sqrt()
                            } else {
                                f64::NEG_INFINITY
                            }
                        })
                        .collect();
                    let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let w: Vec<f64> = logits.iter().map(|l| (l - mx).exp()).collect();
                    let z: f64 = w.iter().sum();
                    for c in r.clone() {
                        out[c] = w.iter().zip(v).map(|(wj, vj)| wj * vj[c]).sum::<f64>() / z;
                    }
                }
                out
            })
            .collect()
    }
    fn gelu_tanh(x: f64) -> f64 {
        0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
    }

    struct Weights(HashMap<String, Tensor>);
    impl Weights {
        fn m(&self, k: &str) -> M {
            self.0[k].to_dtype(DType::F64).unwrap().to_vec2().unwrap()
        }
        fn v(&self, k: &str) -> Vec<f64> {
            self.0[k].to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        }
    }

    fn value(i: usize, salt: f64) -> f32 {
        ((i as f64 * 0.7351 + salt).sin() * 0.6) as f32
    }

    #[test]
    fn block_matches_f64_reference() {
        // Action-expert shape (A ≠ D), two modulation groups, a cached prefix and a mask.
        let dims = BlockDims { dim: 6, heads: 2, head_dim: 4, ffn_dim: 10 };
        let (d, a, f, eps) = (dims.dim, dims.attn_dim(), dims.ffn_dim, 1e-6);
        let dev = &Device::Cpu;
        let mut shapes: Vec<(String, Vec<usize>)> = vec![
            ("modulation".into(), vec![1, 6, d]),
            ("norm3.weight".into(), vec![d]),
            ("norm3.bias".into(), vec![d]),
        ];
        for m in ["self_attn", "cross_attn"] {
            for p in ["q", "k", "v"] {
                shapes.push((format!("{m}.{p}.weight"), vec![a, d]));
                shapes.push((format!("{m}.{p}.bias"), vec![a]));
            }
            shapes.push((format!("{m}.o.weight"), vec![d, a]));
            shapes.push((format!("{m}.o.bias"), vec![d]));
            shapes.push((format!("{m}.norm_q.weight"), vec![a]));
            shapes.push((format!("{m}.norm_k.weight"), vec![a]));
        }
        shapes.extend([
            ("ffn.0.weight".into(), vec![f, d]),
            ("ffn.0.bias".into(), vec![f]),
            ("ffn.2.weight".into(), vec![d, f]),
            ("ffn.2.bias".into(), vec![d]),
        ]);
        let tensors: HashMap<String, Tensor> = shapes
            .iter()
            .enumerate()
            .map(|(n, (k, s))| {
                let len: usize = s.iter().product();
                let vals: Vec<f32> = (0..len)
                    .map(|i| value(i, n as f64) + if k.contains("norm") && k.ends_with("weight") { 1.0 } else { 0.0 })
                    .collect();
                (k.clone(), Tensor::from_vec(vals, s.as_slice(), dev).unwrap())
            })
            .collect();
        let w = Weights(tensors.clone());
        let block = Block::new(&dims, eps, VarBuilder::from_tensors(tensors, DType::F32, dev)).unwrap();

        let (s, groups, np, lc) = (4, 2, 3, 5); // 4 tokens in 2 groups, 3 prefix keys, 5 context rows
        let mk = |n: usize, c: usize, salt: f64| -> M {
            (0..n).map(|i| (0..c).map(|j| value(i * c + j, salt) as f64).collect()).collect()
        };
        let to_t = |x: &M| {
            Tensor::from_vec(x.concat().iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, x.len(), x[0].len()), dev)
                .unwrap()
        };
        let (h, t_mod, ctx) = (mk(s, d, 10.0), mk(groups * 6, d, 11.0), mk(lc, d, 12.0));
        let (pk, pv) = (mk(np, a, 13.0), mk(np, a, 14.0));
        let positions: Vec<f64> = (0..s).map(|p| p as f64 * 1.5).collect();
        let table = RopeTable::positions_1d(
            RopeAxis { pairs: dims.head_dim / 2, theta: 10000.0 },
            &positions,
            RopeFreqs::F64,
            RopePairing::Interleaved,
            dev,
        )
        .unwrap();
        let allowed = |i: usize, j: usize| !(i < 2 && j == 1); // group 0 may not see prefix key 1
        let mask = crate::nn::attention::additive_mask(s, np + s, dev, allowed).unwrap();

        let tm = Tensor::from_vec(t_mod.concat().iter().map(|&v| v as f32).collect::<Vec<_>>(), (groups, 6, d), dev)
            .unwrap();
        let cross = block.cross_attn().context_kv(&to_t(&ctx)).unwrap();
        let prefix = KvCache {
            k: split_heads(&to_t(&pk), dims.heads).unwrap(),
            v: split_heads(&to_t(&pv), dims.heads).unwrap(),
        };
        let (got, own) = block.forward(&to_t(&h), &tm, &table, Some(&mask), Some(&prefix), &cross).unwrap();
        let kv_only = block.self_kv(&to_t(&h), &tm, &table).unwrap();
        assert_eq!(
            own.k.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            kv_only.k.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );

        // reference, spec §3 steps 1–7
        let modt = w.v("modulation");
        let md: Vec<Vec<Vec<f64>>> = (0..groups)
            .map(|g| (0..6).map(|c| (0..d).map(|j| modt[c * d + j] + t_mod[g * 6 + c][j]).collect()).collect())
            .collect();
        let gr = |i: usize| i / (s / groups);
        let u: M = (0..s)
            .map(|i| {
                ln(&h[i], eps).iter().enumerate().map(|(j, x)| x * (1.0 + md[gr(i)][1][j]) + md[gr(i)][0][j]).collect()
            })
            .collect();
        let sa = |p: &str| (w.m(&format!("self_attn.{p}.weight")), w.v(&format!("self_attn.{p}.bias")));
        let ang: M = table.angles().to_dtype(DType::F64).unwrap().to_vec2().unwrap();
        let q: M = lin(&u, &sa("q").0, &sa("q").1)
            .iter()
            .enumerate()
            .map(|(i, r)| rope(&rms(r, &w.v("self_attn.norm_q.weight"), eps), &ang[i], dims.heads))
            .collect();
        let k: M = lin(&u, &sa("k").0, &sa("k").1)
            .iter()
            .enumerate()
            .map(|(i, r)| rope(&rms(r, &w.v("self_attn.norm_k.weight"), eps), &ang[i], dims.heads))
            .collect();
        let v = lin(&u, &sa("v").0, &sa("v").1);
        let keys: M = pk.iter().chain(&k).cloned().collect();
        let vals: M = pv.iter().chain(&v).cloned().collect();
        let att = lin(&mha(&q, &keys, &vals, dims.heads, allowed), &sa("o").0, &sa("o").1);
        let h1: M = (0..s).map(|i| (0..d).map(|j| h[i][j] + md[gr(i)][2][j] * att[i][j]).collect()).collect();
        let ca = |p: &str| (w.m(&format!("cross_attn.{p}.weight")), w.v(&format!("cross_attn.{p}.bias")));
        let y: M = h1
            .iter()
            .map(|r| {
                ln(r, eps).iter().zip(w.v("norm3.weight")).zip(w.v("norm3.bias")).map(|((x, g), b)| x * g + b).collect()
            })
            .collect();
        let cq: M =
            lin(&y, &ca("q").0, &ca("q").1).iter().map(|r| rms(r, &w.v("cross_attn.norm_q.weight"), eps)).collect();
        let ck: M =
            lin(&ctx, &ca("k").0, &ca("k").1).iter().map(|r| rms(r, &w.v("cross_attn.norm_k.weight"), eps)).collect();
        let cv = lin(&ctx, &ca("v").0, &ca("v").1);
        let co = lin(&mha(&cq, &ck, &cv, dims.heads, |_, _| true), &ca("o").0, &ca("o").1);
        let h2: M = (0..s).map(|i| (0..d).map(|j| h1[i][j] + co[i][j]).collect()).collect();
        let z: M = (0..s)
            .map(|i| {
                ln(&h2[i], eps).iter().enumerate().map(|(j, x)| x * (1.0 + md[gr(i)][4][j]) + md[gr(i)][3][j]).collect()
            })
            .collect();
        let f0: M = lin(&z, &w.m("ffn.0.weight"), &w.v("ffn.0.bias"))
            .iter()
            .map(|r| r.iter().map(|&x| gelu_tanh(x)).collect())
            .collect();
        let f2 = lin(&f0, &w.m("ffn.2.weight"), &w.v("ffn.2.bias"));
        let want: M = (0..s).map(|i| (0..d).map(|j| h2[i][j] + md[gr(i)][5][j] * f2[i][j]).collect()).collect();

        let got: M = got.squeeze(0).unwrap().to_dtype(DType::F64).unwrap().to_vec2().unwrap();
        for (i, (gr_, wr)) in got.iter().zip(&want).enumerate() {
            for (j, (g, w)) in gr_.iter().zip(wr).enumerate() {
                assert!((g - w).abs() < 2e-5 * (1.0 + w.abs()), "h[{i}][{j}] = {g}, want {w}");
            }
        }
        let own_k: M =
            merge_heads(&own.k).unwrap().squeeze(0).unwrap().to_dtype(DType::F64).unwrap().to_vec2().unwrap();
        for (g, w) in own_k.concat().iter().zip(k.concat()) {
            assert!((g - w).abs() < 1e-5, "k̃ {g} vs {w}");
        }
    }

    #[test]
    fn ffn_is_gelu_tanh_between_two_linears() {
        let d = &Device::Cpu;
        let vb = VarBuilder::from_tensors(
            HashMap::from([
                ("0.weight".to_string(), Tensor::new(&[[1f32, -1.], [0.5, 2.]], d).unwrap()),
                ("0.bias".to_string(), Tensor::new(&[0f32, 1.], d).unwrap()),
                ("2.weight".to_string(), Tensor::new(&[[1f32, 0.], [0., 1.]], d).unwrap()),
                ("2.bias".to_string(), Tensor::new(&[0f32, 0.], d).unwrap()),
            ]),
            DType::F32,
            d,
        );
        // layer 0: [1 − 2, 0.5 + 4 + 1] = [−1, 5.5]; GELU-tanh; identity layer 2
        let got = Ffn::new(2, 2, vb).unwrap().forward(&Tensor::new(&[[1f32, 2.]], d).unwrap()).unwrap();
        for (g, w) in got.to_vec2::<f32>().unwrap()[0].iter().zip([gelu_tanh(-1.0), gelu_tanh(5.5)]) {
            assert!((*g as f64 - w).abs() < 1e-6, "{g} vs {w}");
        }
    }
}
