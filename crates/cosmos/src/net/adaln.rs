//! `blocks.{l}.adaln_modulation_{self_attn,cross_attn,mlp}` of every block as one table (spec
//! §3.2): each is `Sequential(SiLU, Linear(D→r), Linear(r→3D))` of the same `SiLU(e)`, so all
//! 3L of them run as one GEMM (the stacked `V`s) and one batched GEMM (the `U`s) per forward,
//! instead of 6L small GEMMs inside the blocks.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use wamachine_core::nn::{Combined, Linear};

use crate::config::Config;

/// The sub-layers of a block, in table order.
const SUBLAYERS: [&str; 3] = ["adaln_modulation_self_attn", "adaln_modulation_cross_attn", "adaln_modulation_mlp"];

/// The stacked AdaLN-LoRA modulations of every block.
#[derive(Clone, Debug)]
pub(crate) struct AdaLnTable {
    /// `[V_{0,0}; V_{0,1}; …; V_{L-1,2}]` `[3L·r, D]`.
    down: Linear,
    /// `U_{l,j}ᵀ` `[3L, r, 3D]` (contiguous).
    up_t: Combined,
    rank: usize,
}

impl AdaLnTable {
    /// Reads every block's modulation weights under `blocks` (`{l}.{sublayer}.{1,2}.weight`).
    pub(crate) fn new(cfg: &Config, blocks: VarBuilder) -> Result<Self> {
        let (d, r) = (cfg.model_channels, cfg.adaln_lora_dim);
        let vbs: Vec<VarBuilder> = (0..cfg.num_blocks).flat_map(|l| SUBLAYERS.map(|s| blocks.pp(l).pp(s))).collect();
        let down = Linear::stacked(d, r, false, &vbs.iter().map(|vb| vb.pp("1")).collect::<Vec<_>>())?;
        let ups = vbs.iter().map(|vb| vb.pp("2").get((3 * d, r), "weight")).collect::<Result<Vec<_>>>()?;
        let up_t = Combined::new(ups, |u| Tensor::stack(u, 0)?.transpose(1, 2)?.contiguous())?;
        Ok(Self { down, up_t, rank: r })
    }

    /// `raw_{l,j} = U_{l,j}·(V_{l,j}·SiLU(e))` for `emb_silu` `[B, T, D]`: `[3L, B, T, 3D]`
    /// (row `3l + j`: block l, sub-layer j = self-attn, cross-attn, MLP), before the LoRA term.
    pub(crate) fn raw(&self, emb_silu: &Tensor) -> Result<Tensor> {
        let (b, t, _) = emb_silu.dims3()?;
        let up_t = self.up_t.get()?;
        let n = up_t.dim(0)?;
        let v = self.down.forward(emb_silu)?.reshape((b * t, n, self.rank))?.transpose(0, 1)?.contiguous()?;
        v.matmul(&up_t)?.reshape((n, b, t, ()))
    }

    /// `raw + a` (the AdaLN-LoRA term `a` `[B, T, 3D]`): every modulation of the forward.
    pub(crate) fn forward(&self, emb_silu: &Tensor, lora: &Tensor) -> Result<Modulations> {
        Ok(Modulations(self.raw(emb_silu)?.broadcast_add(lora)?))
    }
}

/// Every block's modulations of one forward, `[3L, B, T, 3D]` ([`AdaLnTable::forward`]).
#[derive(Clone, Debug)]
pub struct Modulations(pub(crate) Tensor);

impl Modulations {
    /// Shift, scale and gate `[B, T, 1, 1, D]` of block `l`'s sub-layer `j` (0 self-attn, 1
    /// cross-attn, 2 MLP), broadcasting over the tokens of their latent frame (views).
    pub(crate) fn chunks(&self, l: usize, j: usize) -> Result<Vec<Tensor>> {
        let row = self.0.get(3 * l + j)?;
        row.chunk(3, D::Minus1)?.into_iter().map(|c| c.unsqueeze(2)?.unsqueeze(2)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    /// Two blocks, D = 2, r = 1: every table row is its own U·(V·e) + a.
    #[test]
    fn table_rows_are_each_modulation() {
        let d = &Device::Cpu;
        let cfg = Config { model_channels: 2, num_heads: 1, adaln_lora_dim: 1, num_blocks: 2, ..Config::libero_2b() };
        let mut tensors = HashMap::new();
        for l in 0..2 {
            for (j, s) in SUBLAYERS.iter().enumerate() {
                let k = (3 * l + j) as f32;
                tensors.insert(format!("{l}.{s}.1.weight"), Tensor::new(&[[1f32 + k, 2.]], d).unwrap());
                let up: Vec<f32> = (1..=6).map(|i| i as f32 * (k + 1.)).collect();
                tensors.insert(format!("{l}.{s}.2.weight"), Tensor::from_vec(up, (6, 1), d).unwrap());
            }
        }
        let table = AdaLnTable::new(&cfg, VarBuilder::from_tensors(tensors, DType::F32, d)).unwrap();
        // e_silu [1, 2 frames, 2]; frame 1 of modulation k: V·e = 0.5·(1 + k) + 0.5
        let e = Tensor::new(&[[[0f32, 0.], [0.5, 0.25]]], d).unwrap();
        let lora = Tensor::ones((1, 2, 6), DType::F32, d).unwrap();
        let m = table.forward(&e, &lora).unwrap();
        assert_eq!(m.0.dims(), [6, 1, 2, 6]);
        for k in 0..6 {
            let ve = 0.5 * (1. + k as f32) + 0.5;
            let want: Vec<f32> = (1..=6).map(|i| 1. + ve * i as f32 * (k as f32 + 1.)).collect();
            assert_eq!(m.0.get(k).unwrap().to_vec3::<f32>().unwrap()[0], vec![vec![1.; 6], want], "row {k}");
        }
        // block 1's MLP (row 5): shift, scale, gate per frame
        let c = m.chunks(1, 2).unwrap();
        assert_eq!(c.len(), 3);
        assert_eq!(c[2].dims(), &[1, 2, 1, 1, 2]);
        let ve = 0.5 * 6. + 0.5;
        let scale: Vec<f32> = [3., 4.].iter().map(|i| 1. + ve * i * 6.).collect();
        assert_eq!(c[1].flatten_all().unwrap().to_vec1::<f32>().unwrap(), [vec![1., 1.], scale].concat());
    }
}
