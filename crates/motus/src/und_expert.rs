//! The understanding expert, keys `und_expert.*` (spec §2.3): the VLM adapter and plain pre-norm
//! blocks (no time conditioning, no gates) that project into the video head space.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::wan::Ffn;

use crate::config::Config;
use crate::nn::{HeadSpace, Mlp3};
use crate::vlm::VlmFeatures;

/// `und_expert`.
#[derive(Clone, Debug)]
pub struct UndExpert {
    vlm_adapter: Mlp3,
    pub(crate) blocks: Vec<UndBlock>,
    vlm_dim: usize,
}

impl UndExpert {
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let u = &cfg.und;
        let blocks =
            (0..u.num_layers).map(|l| UndBlock::new(cfg, vb.pp(format!("blocks.{l}")))).collect::<Result<_>>()?;
        Ok(Self { vlm_adapter: Mlp3::new(u.vlm_dim, u.dim, vb.pp("vlm_adapter"))?, blocks, vlm_dim: u.vlm_dim })
    }

    /// `h_u^0 = mlp3_adapter(VLM last hidden)` `[B, L_u, D_u]` (spec §4.4).
    pub(crate) fn adapt(&self, vlm: &VlmFeatures) -> Result<Tensor> {
        let x = vlm.last_hidden();
        if x.dim(2)? != self.vlm_dim {
            candle_core::bail!("VLM hidden width is {}, the und adapter reads {}", x.dim(2)?, self.vlm_dim);
        }
        self.vlm_adapter.forward(x)
    }
}

/// `blocks.{l}`: the und block of coupled group l.
#[derive(Clone, Debug)]
pub(crate) struct UndBlock {
    pub(crate) attn: HeadSpace,
    pub(crate) ffn: Ffn,
}

impl UndBlock {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let u = &cfg.und;
        Ok(Self {
            attn: HeadSpace::new("und", u.dim, cfg.num_heads(), cfg.head_dim(), u.eps, vb.clone())?,
            ffn: Ffn::new(u.dim, u.ffn_dim, vb.pp("ffn"))?,
        })
    }
}
