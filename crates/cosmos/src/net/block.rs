//! `blocks.{l}`: self-attention, cross-attention and MLP, each behind a parameter-free
//! LayerNorm with AdaLN-LoRA shift/scale/gate per latent frame (spec §3.2).

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;
use wamachine_core::nn::{gated_add, layer_norm_modulate, KvCache, RopeTable};

use super::attention::Attention;
use super::mlp::Mlp;
use super::t_embedder::TimeEmbedding;
use super::{Linear, EPS};
use crate::config::Config;

/// `adaln_modulation_*`: `Sequential(SiLU, Linear(D→r), Linear(r→k·D))` (index 0 has no
/// parameters; SiLU(e) is computed once per forward in [`TimeEmbedding::emb_silu`]).
#[derive(Clone, Debug)]
pub(crate) struct AdaLnModulation {
    down: Linear,
    up: Linear,
}

impl AdaLnModulation {
    pub(crate) fn new(cfg: &Config, chunks: usize, vb: VarBuilder) -> Result<Self> {
        let (d, r) = (cfg.model_channels, cfg.adaln_lora_dim);
        Ok(Self { down: Linear::new(d, r, vb.pp("1"))?, up: Linear::new(r, chunks * d, vb.pp("2"))? })
    }

    /// `U·(V·SiLU(e))` `[B, T, k·D]`, before the AdaLN-LoRA term is added.
    pub(crate) fn forward(&self, emb_silu: &Tensor) -> Result<Tensor> {
        self.up.forward(&self.down.forward(emb_silu)?)
    }
}

/// `raw + lora` split into `k` vectors `[B, T, 1, 1, D]` (shift, scale[, gate]) that broadcast
/// over the tokens of their latent frame.
pub(crate) fn modulation_chunks(raw: &Tensor, lora: &Tensor, k: usize) -> Result<Vec<Tensor>> {
    (raw + lora)?.chunk(k, D::Minus1)?.into_iter().map(|c| c.unsqueeze(2)?.unsqueeze(2)).collect()
}

/// Intermediates of one block call (golden `dit.block0.*`).
#[derive(Clone, Debug)]
pub(crate) struct BlockTrace {
    /// Modulations before the LoRA term, `[B, T, 3D]`.
    pub adaln_self_attn_raw: Tensor,
    pub adaln_cross_attn_raw: Tensor,
    pub adaln_mlp_raw: Tensor,
    /// Sub-layer outputs before gating: attention `[B, N, D]`, MLP `[B, T, Hp, Wp, D]`.
    pub self_attn_out: Tensor,
    pub cross_attn_out: Tensor,
    pub mlp_out: Tensor,
}

#[derive(Clone, Debug)]
pub(crate) struct Block {
    self_attn: Attention,
    pub(crate) cross_attn: Attention,
    mlp: Mlp,
    adaln_modulation_self_attn: AdaLnModulation,
    adaln_modulation_cross_attn: AdaLnModulation,
    adaln_modulation_mlp: AdaLnModulation,
}

impl Block {
    pub(crate) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: Attention::new(cfg, cfg.model_channels, vb.pp("self_attn"))?,
            cross_attn: Attention::new(cfg, cfg.crossattn_emb_channels, vb.pp("cross_attn"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
            adaln_modulation_self_attn: AdaLnModulation::new(cfg, 3, vb.pp("adaln_modulation_self_attn"))?,
            adaln_modulation_cross_attn: AdaLnModulation::new(cfg, 3, vb.pp("adaln_modulation_cross_attn"))?,
            adaln_modulation_mlp: AdaLnModulation::new(cfg, 3, vb.pp("adaln_modulation_mlp"))?,
        })
    }

    /// `h_{l+1} = Block_l(h_l)` on `[B, T, Hp, Wp, D]`.
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        time: &TimeEmbedding,
        text_kv: &KvCache,
        rope: &RopeTable,
    ) -> Result<Tensor> {
        self.forward_traced(x, time, text_kv, rope).map(|(h, _)| h)
    }

    /// The block and its intermediates.
    pub(crate) fn forward_traced(
        &self,
        x: &Tensor,
        time: &TimeEmbedding,
        text_kv: &KvCache,
        rope: &RopeTable,
    ) -> Result<(Tensor, BlockTrace)> {
        let (b, t, hp, wp, d) = x.dims5()?;
        let tokens = (b, t * hp * wp, d);
        let grid = (b, t, hp, wp, d);
        let lora = &time.adaln_lora;

        // spec §3.2 (self-attn): y = LN(h)·(1 + scale) + shift; h' = h + gate·Attn(y)
        let adaln_self_attn_raw = self.adaln_modulation_self_attn.forward(&time.emb_silu)?;
        let m = modulation_chunks(&adaln_self_attn_raw, lora, 3)?;
        let y = layer_norm_modulate(x, &m[0], &m[1], EPS)?;
        let self_attn_out = self.self_attn.self_attention(&y.reshape(tokens)?, rope)?;
        let x = gated_add(x, &m[2], &self_attn_out.reshape(grid)?)?;

        // spec §3.2 (cross-attn): text keys/values cached per replan
        let adaln_cross_attn_raw = self.adaln_modulation_cross_attn.forward(&time.emb_silu)?;
        let m = modulation_chunks(&adaln_cross_attn_raw, lora, 3)?;
        let y = layer_norm_modulate(&x, &m[0], &m[1], EPS)?;
        let cross_attn_out = self.cross_attn.cross_attention(&y.reshape(tokens)?, text_kv)?;
        let x = gated_add(&x, &m[2], &cross_attn_out.reshape(grid)?)?;

        // spec §3.2 (MLP)
        let adaln_mlp_raw = self.adaln_modulation_mlp.forward(&time.emb_silu)?;
        let m = modulation_chunks(&adaln_mlp_raw, lora, 3)?;
        let mlp_out = self.mlp.forward(&layer_norm_modulate(&x, &m[0], &m[1], EPS)?)?;
        let x = gated_add(&x, &m[2], &mlp_out)?;

        Ok((
            x,
            BlockTrace {
                adaln_self_attn_raw,
                adaln_cross_attn_raw,
                adaln_mlp_raw,
                self_attn_out,
                cross_attn_out,
                mlp_out,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    /// m = U·(V·SiLU(e)) + a, chunked shift | scale | gate, broadcast per frame.
    #[test]
    fn adaln_lora_modulation() {
        let d = &Device::Cpu;
        let cfg = Config { model_channels: 2, num_heads: 1, adaln_lora_dim: 1, ..Config::libero_2b() };
        let vb = VarBuilder::from_tensors(
            HashMap::from([
                ("1.weight".to_string(), Tensor::new(&[[1f32, 2.]], d).unwrap()),
                ("2.weight".to_string(), Tensor::new(&[[1f32], [2.], [3.], [4.], [5.], [6.]], d).unwrap()),
            ]),
            DType::F32,
            d,
        );
        let ada = AdaLnModulation::new(&cfg, 3, vb).unwrap();
        // e_silu [1, 2 frames, 2]; frame 1: V·e = 0.5 + 2·0.25 = 1
        let e = Tensor::new(&[[[0f32, 0.], [0.5, 0.25]]], d).unwrap();
        let raw = ada.forward(&e).unwrap();
        assert_eq!(raw.to_vec3::<f32>().unwrap()[0], vec![vec![0.; 6], vec![1., 2., 3., 4., 5., 6.]]);
        let lora = Tensor::ones((1, 2, 6), DType::F32, d).unwrap();
        let m = modulation_chunks(&raw, &lora, 3).unwrap();
        assert_eq!(m.len(), 3);
        assert_eq!(m[2].dims(), &[1, 2, 1, 1, 2]);
        assert_eq!(m[1].flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![1., 1., 4., 5.]);
    }
}
