//! `self_attn` / `cross_attn`: attention with per-head q/k RMSNorm (spec §3.2).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{
    attention, merge_heads, norm_rope_heads, split_heads_lazy, split_qkv, KvCache, Linear, RopeTable,
};

use super::RmsNormF32;
use crate::config::Config;

/// The q/k/v projections (bias-free), by what they read.
#[derive(Clone, Debug)]
enum Projections {
    /// Self-attention: q, k and v of the same tokens, stacked `[W_q; W_k; W_v]` `[3D, D]` into
    /// one GEMM.
    Stacked(Linear),
    /// Cross-attention: q of the tokens, k and v of the context.
    Split { q: Linear, k: Linear, v: Linear },
}

/// `Attention`: bias-free q/k/v/output projections and RMSNorm on each q and k head.
/// Self-attention rotates q and k with the 3-D RoPE; cross-attention reads the text keys/values
/// (no RoPE, no mask), which are constant per replan and cached by [`Attention::context_kv`].
#[derive(Clone, Debug)]
pub(crate) struct Attention {
    proj: Projections,
    q_norm: RmsNormF32,
    k_norm: RmsNormF32,
    output_proj: Linear,
    heads: usize,
    scale: f64,
}

impl Attention {
    /// Self-attention: queries, keys and values from the D-wide hidden state.
    pub(crate) fn self_attention(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.model_channels;
        let qkv = Linear::stacked(d, d, false, &[vb.pp("q_proj"), vb.pp("k_proj"), vb.pp("v_proj")])?;
        Self::new(cfg, Projections::Stacked(qkv), vb)
    }

    /// Cross-attention: queries from the D-wide hidden state, keys/values from the
    /// `context_dim`-wide text context.
    pub(crate) fn cross_attention(cfg: &Config, context_dim: usize, vb: VarBuilder) -> Result<Self> {
        let d = cfg.model_channels;
        let proj = Projections::Split {
            q: Linear::no_bias(d, d, vb.pp("q_proj"))?,
            k: Linear::no_bias(context_dim, d, vb.pp("k_proj"))?,
            v: Linear::no_bias(context_dim, d, vb.pp("v_proj"))?,
        };
        Self::new(cfg, proj, vb)
    }

    fn new(cfg: &Config, proj: Projections, vb: VarBuilder) -> Result<Self> {
        let (d, head_dim) = (cfg.model_channels, cfg.head_dim());
        Ok(Self {
            proj,
            q_norm: RmsNormF32::new(head_dim, vb.pp("q_norm"))?,
            k_norm: RmsNormF32::new(head_dim, vb.pp("k_norm"))?,
            output_proj: Linear::no_bias(d, d, vb.pp("output_proj"))?,
            heads: cfg.num_heads,
            scale: 1.0 / (head_dim as f64).sqrt(),
        })
    }

    /// The cross-attention's three projections (an error on a self-attention).
    fn split(&self) -> Result<(&Linear, &Linear, &Linear)> {
        match &self.proj {
            Projections::Split { q, k, v } => Ok((q, k, v)),
            Projections::Stacked(_) => candle_core::bail!("cosmos attention: a self-attention has no context"),
        }
    }

    /// `[B, N, D]` → heads `[B, H, N, d]` (channel = head·d + j) of `proj(x)`, RMS-normalised.
    /// (Split → RMS per head, fused into one kernel on CUDA; see `norm_rope_heads`.)
    fn heads(&self, proj: &Linear, norm: Option<&RmsNormF32>, x: &Tensor) -> Result<Tensor> {
        let p = proj.forward(x)?;
        match norm {
            Some(norm) => norm_rope_heads(&p, self.heads, &norm.0, None),
            None => split_heads_lazy(&p, self.heads),
        }
    }

    /// `softmax(q kᵀ/√d) v` per head, heads concatenated, then `output_proj`.
    fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        self.output_proj.forward(&merge_heads(&attention(q, k, v, None, self.scale)?)?)
    }

    /// Self-attention over all tokens `y` `[B, N, D]`: q, k = RoPE(RMS(·)), the three
    /// projections in one GEMM (on CUDA v is a head view into its output).
    pub(crate) fn attend_self(&self, y: &Tensor, rope: &RopeTable) -> Result<Tensor> {
        let Projections::Stacked(qkv) = &self.proj else {
            candle_core::bail!("cosmos attention: a cross-attention attends to a context")
        };
        let (q, k, v) = split_qkv(&qkv.forward(y)?, self.heads)?;
        let q = norm_rope_heads(&q, self.heads, &self.q_norm.0, Some(rope))?;
        let k = norm_rope_heads(&k, self.heads, &self.k_norm.0, Some(rope))?;
        self.attend(&q, &k, &v)
    }

    /// The heads q, k, v `[B, H, N, d]` of all tokens `y` `[B, N, D]` (q and k normalised and
    /// rotated).
    fn self_heads(&self, y: &Tensor, rope: &RopeTable) -> Result<(Tensor, Tensor, Tensor)> {
        let Projections::Stacked(qkv) = &self.proj else {
            candle_core::bail!("cosmos attention: a cross-attention attends to a context")
        };
        let (q, k, v) = split_qkv(&qkv.forward(y)?, self.heads)?;
        let q = norm_rope_heads(&q, self.heads, &self.q_norm.0, Some(rope))?;
        let k = norm_rope_heads(&k, self.heads, &self.k_norm.0, Some(rope))?;
        Ok((q, k, v))
    }

    /// Self-attention of the tokens `rows` (u32) of `y` `[B, N, D]` to all of them: the
    /// attention output of those rows, `[B, n, D]`.
    pub(crate) fn attend_self_rows(&self, y: &Tensor, rows: &Tensor, rope: &RopeTable) -> Result<Tensor> {
        let (q, k, v) = self.self_heads(y, rope)?;
        self.attend(&q.contiguous()?.index_select(rows, 2)?, &k, &v)
    }

    /// The attention probabilities of the tokens `rows` of `y` `[B, N, D]` to every token,
    /// averaged over heads and those rows: `[B, N]` (f32).
    pub(crate) fn attention_to(&self, y: &Tensor, rows: &Tensor, rope: &RopeTable) -> Result<Tensor> {
        let (q, k, _) = self.self_heads(y, rope)?;
        let q = q.contiguous()?.index_select(rows, 2)?;
        let logits = (q * self.scale)?.matmul(&k.contiguous()?.t()?)?.to_dtype(candle_core::DType::F32)?;
        candle_nn::ops::softmax_last_dim(&logits)?.mean(1)?.mean(1)
    }

    /// Keys `RMS(c·Wkᵀ)` and values `c·Wvᵀ` of a context `[B, M, Dc]`, `[B, H, M, d]` each.
    pub(crate) fn context_kv(&self, context: &Tensor) -> Result<KvCache> {
        let (_, k, v) = self.split()?;
        Ok(KvCache { k: self.heads(k, Some(&self.k_norm), context)?, v: self.heads(v, None, context)? })
    }

    /// Cross-attention of `y` `[B, N, D]` to cached context keys/values.
    pub(crate) fn attend_context(&self, y: &Tensor, kv: &KvCache) -> Result<Tensor> {
        let (q, _, _) = self.split()?;
        let q = self.heads(q, Some(&self.q_norm), y)?;
        self.attend(&q, &kv.k, &kv.v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;
    use wamachine_core::nn::{RopeAxis, RopeFreqs, RopePairing};

    fn weights(rows: usize, cols: usize, seed: f64) -> Vec<f64> {
        (0..rows * cols).map(|i| ((i as f64 + 1.0) * seed).sin() * 0.5).collect()
    }

    fn matvec(w: &[f64], x: &[f64]) -> Vec<f64> {
        w.chunks(x.len()).map(|r| r.iter().zip(x).map(|(a, b)| a * b).sum()).collect()
    }

    fn rms(x: &[f64], g: &[f64]) -> Vec<f64> {
        let r = (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64 + 1e-6).sqrt();
        x.iter().zip(g).map(|(v, g)| v / r * g).collect()
    }

    /// rotate-half: channel j pairs with j + d/2, both with angle φ_j
    fn rope(x: &[f64], ang: &[f64]) -> Vec<f64> {
        let h = x.len() / 2;
        let mut y = vec![0.0; x.len()];
        for j in 0..h {
            let (c, s) = (ang[j].cos(), ang[j].sin());
            y[j] = x[j] * c - x[j + h] * s;
            y[j + h] = x[j + h] * c + x[j] * s;
        }
        y
    }

    /// Self- and cross-attention against a scalar f64 evaluation of spec §3.2 (2 heads of 12).
    #[test]
    fn matches_spec_reference() {
        let d = &Device::Cpu;
        let (dm, heads, dc, n, m) = (24usize, 2usize, 5usize, 4usize, 3usize);
        let hd = dm / heads;
        let cfg = Config { model_channels: dm, num_heads: heads, crossattn_emb_channels: dc, ..Config::libero_2b() };
        let shapes = [("q_proj", dm, dm), ("k_proj", dm, dm), ("v_proj", dm, dm), ("output_proj", dm, dm)];
        let mut ws: HashMap<String, Vec<f64>> = HashMap::new();
        let mut tensors = HashMap::new();
        for (prefix, kv_in) in [("sa", dm), ("ca", dc)] {
            for (i, (name, r, c)) in shapes.iter().enumerate() {
                let c = if matches!(*name, "k_proj" | "v_proj") { kv_in } else { *c };
                let w = weights(*r, c, 0.37 + i as f64 * 0.11 + kv_in as f64 * 0.01);
                tensors.insert(
                    format!("{prefix}.{name}.weight"),
                    Tensor::from_vec(w.iter().map(|&v| v as f32).collect::<Vec<_>>(), (*r, c), d).unwrap(),
                );
                ws.insert(format!("{prefix}.{name}"), w.iter().map(|&v| v as f32 as f64).collect());
            }
            for (i, name) in ["q_norm", "k_norm"].iter().enumerate() {
                let g: Vec<f64> = (0..hd).map(|j| 1.0 + 0.1 * ((j + i) as f64).cos()).collect();
                tensors.insert(
                    format!("{prefix}.{name}.weight"),
                    Tensor::from_vec(g.iter().map(|&v| v as f32).collect::<Vec<_>>(), hd, d).unwrap(),
                );
                ws.insert(format!("{prefix}.{name}"), g.iter().map(|&v| v as f32 as f64).collect());
            }
        }
        let vb = VarBuilder::from_tensors(tensors, DType::F32, d);
        let sa = Attention::self_attention(&cfg, vb.pp("sa")).unwrap();
        let ca = Attention::cross_attention(&cfg, dc, vb.pp("ca")).unwrap();
        let y: Vec<f64> = (0..n * dm).map(|i| ((i as f64) * 0.71).cos() as f32 as f64).collect();
        let mut c: Vec<f64> = (0..m * dc).map(|i| ((i as f64) * 1.3).sin() as f32 as f64).collect();
        c[(m - 1) * dc..].iter_mut().for_each(|v| *v = 0.0); // a zero padding row, attended to
        let axes = [
            RopeAxis { pairs: 2, theta: 10000.0 },
            RopeAxis { pairs: 2, theta: 300.0 },
            RopeAxis { pairs: 2, theta: 300.0 },
        ];
        let table = RopeTable::grid_3d(
            axes,
            (1, 2, 2),
            RopeFreqs::F32 { round_exponents_to_bf16: false },
            RopePairing::Halves,
            d,
        )
        .unwrap();
        let angles = table.angles().to_vec2::<f32>().unwrap();
        let yt = Tensor::from_vec(y.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, n, dm), d).unwrap();
        let ct = Tensor::from_vec(c.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, m, dc), d).unwrap();
        let got_sa = sa.attend_self(&yt, &table).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let got_ca = ca
            .attend_context(&yt, &ca.context_kv(&ct).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();

        let reference = |p: &str, kv_rows: &[Vec<f64>], with_rope: bool| -> Vec<f64> {
            let w = |k: &str| &ws[&format!("{p}.{k}")];
            let rows: Vec<Vec<f64>> = (0..n).map(|i| y[i * dm..(i + 1) * dm].to_vec()).collect();
            let head = |v: &[f64], h: usize| v[h * hd..(h + 1) * hd].to_vec();
            let mut out = vec![0.0; n * dm];
            let mut concat = vec![vec![0.0; dm]; n];
            for h in 0..heads {
                let ang = |i: usize| angles[i].iter().map(|&a| a as f64).collect::<Vec<_>>();
                let q: Vec<Vec<f64>> = (0..n)
                    .map(|i| {
                        let q = rms(&head(&matvec(w("q_proj"), &rows[i]), h), w("q_norm"));
                        if with_rope {
                            rope(&q, &ang(i))
                        } else {
                            q
                        }
                    })
                    .collect();
                let k: Vec<Vec<f64>> = kv_rows
                    .iter()
                    .enumerate()
                    .map(|(j, r)| {
                        let k = rms(&head(&matvec(w("k_proj"), r), h), w("k_norm"));
                        if with_rope {
                            rope(&k, &ang(j))
                        } else {
                            k
                        }
                    })
                    .collect();
                let v: Vec<Vec<f64>> = kv_rows.iter().map(|r| head(&matvec(w("v_proj"), r), h)).collect();
                for i in 0..n {
                    let logits: Vec<f64> = k
                        .iter()
                        .map(|kj| q[i].iter().zip(kj).map(|(a, b)| a * b).sum::<f64>() / (hd as f64).sqrt())
                        .collect();
                    let mx = logits.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = logits.iter().map(|l| (l - mx).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for ch in 0..hd {
                        concat[i][h * hd + ch] = e.iter().zip(&v).map(|(a, vj)| a * vj[ch]).sum::<f64>() / z;
                    }
                }
            }
            for i in 0..n {
                out[i * dm..(i + 1) * dm].copy_from_slice(&matvec(w("output_proj"), &concat[i]));
            }
            out
        };
        let self_rows: Vec<Vec<f64>> = (0..n).map(|i| y[i * dm..(i + 1) * dm].to_vec()).collect();
        let ctx_rows: Vec<Vec<f64>> = (0..m).map(|i| c[i * dc..(i + 1) * dc].to_vec()).collect();
        for (got, want) in [(got_sa, reference("sa", &self_rows, true)), (got_ca, reference("ca", &ctx_rows, false))] {
            for (a, b) in got.iter().zip(&want) {
                assert!((*a as f64 - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
    }
}
