//! `blocks.{l}`: self-attention, cross-attention and MLP, each behind a parameter-free
//! LayerNorm with AdaLN-LoRA shift/scale/gate per latent frame (spec §3.2).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{gated_add, layer_norm_modulate, KvCache, RopeTable};

use super::adaln::Modulations;
use super::attention::Attention;
use super::mlp::Mlp;
use super::EPS;
use crate::config::Config;

/// Intermediates of one block call (golden `dit.block0.*`; the modulations before the LoRA
/// term are rows of [`super::adaln::AdaLnTable::raw`]).
#[derive(Clone, Debug)]
pub(crate) struct BlockTrace {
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
    /// Row of this block in the forward's [`Modulations`].
    index: usize,
}

impl Block {
    /// Block `index` (its AdaLN modulations are read by [`super::adaln::AdaLnTable`]).
    pub(crate) fn new(cfg: &Config, index: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: Attention::self_attention(cfg, vb.pp("self_attn"))?,
            cross_attn: Attention::cross_attention(cfg, cfg.crossattn_emb_channels, vb.pp("cross_attn"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
            index,
        })
    }

    /// `h_{l+1} = Block_l(h_l)` on `[B, T, Hp, Wp, D]`.
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        modulations: &Modulations,
        text_kv: &KvCache,
        rope: &RopeTable,
    ) -> Result<Tensor> {
        self.forward_traced(x, modulations, text_kv, rope).map(|(h, _)| h)
    }

    /// `Block_l` on the tokens `rows` (u32 on the flattened `T·Hp·Wp` axis; `frames` their
    /// latent frames) of `x` `[B, T, Hp, Wp, D]`: the other tokens serve as keys and values
    /// and keep their input values. The rows equal those of [`Block::forward`].
    pub(crate) fn forward_rows(
        &self,
        x: &Tensor,
        rows: &Tensor,
        frames: &Tensor,
        modulations: &Modulations,
        text_kv: &KvCache,
        rope: &RopeTable,
    ) -> Result<Tensor> {
        let (b, t, hp, wp, d) = x.dims5()?;
        let n = t * hp * wp;
        let tokens = x.reshape((b, n, d))?;
        // the modulation rows of the computed tokens' frames, [B, n, D]
        let per_row = |m: &Tensor| m.squeeze(3)?.squeeze(2)?.contiguous()?.index_select(frames, 1);

        // spec §3.2 (self-attn): every token's keys and values, the computed rows' queries
        let m = modulations.chunks(self.index, 0)?;
        let y = layer_norm_modulate(x, &m[0], &m[1], EPS)?.reshape((b, n, d))?;
        let attn = self.self_attn.attend_self_rows(&y, rows, rope)?;
        let h = gated_add(&tokens.contiguous()?.index_select(rows, 1)?, &per_row(&m[2])?, &attn)?;

        // spec §3.2 (cross-attn), (MLP): per token
        let m = modulations.chunks(self.index, 1)?;
        let y = layer_norm_modulate(&h, &per_row(&m[0])?, &per_row(&m[1])?, EPS)?;
        let h = gated_add(&h, &per_row(&m[2])?, &self.cross_attn.attend_context(&y, text_kv)?)?;
        let m = modulations.chunks(self.index, 2)?;
        let y = layer_norm_modulate(&h, &per_row(&m[0])?, &per_row(&m[1])?, EPS)?;
        let h = gated_add(&h, &per_row(&m[2])?, &self.mlp.forward(&y)?)?;

        // the computed rows written back in place
        let index = rows.reshape((1, (), 1))?.broadcast_as(h.dims())?.contiguous()?;
        tokens.contiguous()?.scatter(&index, &h.to_dtype(tokens.dtype())?.contiguous()?, 1)?.reshape((b, t, hp, wp, d))
    }

    /// The self-attention the tokens `rows` of `x` pay to every token at this block's input,
    /// averaged over heads and rows, `[B, N]`.
    pub(crate) fn attention_to(
        &self,
        x: &Tensor,
        rows: &Tensor,
        modulations: &Modulations,
        rope: &RopeTable,
    ) -> Result<Tensor> {
        let (b, t, hp, wp, d) = x.dims5()?;
        let m = modulations.chunks(self.index, 0)?;
        let y = layer_norm_modulate(x, &m[0], &m[1], EPS)?.reshape((b, t * hp * wp, d))?;
        self.self_attn.attention_to(&y, rows, rope)
    }

    /// The block and its intermediates.
    pub(crate) fn forward_traced(
        &self,
        x: &Tensor,
        modulations: &Modulations,
        text_kv: &KvCache,
        rope: &RopeTable,
    ) -> Result<(Tensor, BlockTrace)> {
        let (b, t, hp, wp, d) = x.dims5()?;
        let tokens = (b, t * hp * wp, d);
        let grid = (b, t, hp, wp, d);

        // spec §3.2 (self-attn): y = LN(h)·(1 + scale) + shift; h' = h + gate·Attn(y)
        let m = modulations.chunks(self.index, 0)?;
        let y = layer_norm_modulate(x, &m[0], &m[1], EPS)?;
        let self_attn_out = self.self_attn.attend_self(&y.reshape(tokens)?, rope)?;
        let x = gated_add(x, &m[2], &self_attn_out.reshape(grid)?)?;

        // spec §3.2 (cross-attn): text keys/values cached per replan
        let m = modulations.chunks(self.index, 1)?;
        let y = layer_norm_modulate(&x, &m[0], &m[1], EPS)?;
        let cross_attn_out = self.cross_attn.attend_context(&y.reshape(tokens)?, text_kv)?;
        let x = gated_add(&x, &m[2], &cross_attn_out.reshape(grid)?)?;

        // spec §3.2 (MLP)
        let m = modulations.chunks(self.index, 2)?;
        let mlp_out = self.mlp.forward(&layer_norm_modulate(&x, &m[0], &m[1], EPS)?)?;
        let x = gated_add(&x, &m[2], &mlp_out)?;

        Ok((x, BlockTrace { self_attn_out, cross_attn_out, mlp_out }))
    }
}
