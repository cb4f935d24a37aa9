//! `ResidualBlock` and `AttentionBlock` (spec §2), shared by both versions.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::conv::{CausalConv3d, Conv2d};
use crate::norm::RmsNorm;
use crate::resume::{FeatCache, Resumable};

/// `x + residual(x)` with `residual = RMS → SiLU → CausalConv3d k3 → RMS → SiLU → (Dropout) →
/// CausalConv3d k3` and a 1×1×1 CausalConv3d shortcut when the width changes (spec §2).
#[derive(Clone, Debug)]
pub struct ResidualBlock {
    norm1: RmsNorm,
    conv1: CausalConv3d,
    norm2: RmsNorm,
    conv2: CausalConv3d,
    shortcut: Option<CausalConv3d>,
}

impl ResidualBlock {
    /// Keys `residual.{0,2,3,6}.*`, `shortcut.*` (when `cin ≠ cout`).
    pub fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let r = vb.pp("residual");
        Ok(Self {
            norm1: RmsNorm::new(cin, false, r.pp(0))?,
            conv1: CausalConv3d::new(cin, cout, 3, 3, 1, r.pp(2))?,
            norm2: RmsNorm::new(cout, false, r.pp(3))?,
            conv2: CausalConv3d::new(cout, cout, 3, 3, 1, r.pp(6))?,
            shortcut: if cin != cout { Some(CausalConv3d::new(cin, cout, 1, 1, 0, vb.pp("shortcut"))?) } else { None },
        })
    }

    /// The 1×1×1 shortcut conv when the width changes, else `x`.
    fn shortcut(&self, x: &Tensor) -> Result<Tensor> {
        match &self.shortcut {
            Some(conv) => conv.forward(x),
            None => Ok(x.clone()),
        }
    }
}

impl Module for ResidualBlock {
    /// `x` [B, T, Cin, H, W] → [B, T, Cout, H, W].
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.shortcut(x)?;
        let y = self.conv1.forward(&self.norm1.forward_silu(x)?)?;
        self.conv2.forward_add(&self.norm2.forward_silu(&y)?, &h)
    }
}

impl Resumable for ResidualBlock {
    /// The two k3 convs carry their tails (the 1×1×1 shortcut reads one frame).
    fn forward_cached(&self, x: &Tensor, cache: &mut FeatCache) -> Result<Tensor> {
        let h = self.shortcut(x)?;
        let y = self.conv1.forward_cached(&self.norm1.forward_silu(x)?, cache)?;
        self.conv2.forward_cached(&self.norm2.forward_silu(&y)?, cache)? + h
    }
}

/// Single-head self-attention over the `H·W` positions of each frame (spec §2): RMS (images) →
/// 1×1 `to_qkv` → `softmax(q kᵀ/√C) v` → 1×1 `proj` → `+ x`. The attention itself runs in f32.
#[derive(Clone, Debug)]
pub struct AttentionBlock {
    norm: RmsNorm,
    to_qkv: Conv2d,
    proj: Conv2d,
}

impl AttentionBlock {
    /// Keys `norm.gamma`, `to_qkv.*`, `proj.*`.
    pub fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: RmsNorm::new(c, true, vb.pp("norm"))?,
            to_qkv: Conv2d::new(c, 3 * c, 1, 0, 1, vb.pp("to_qkv"))?,
            proj: Conv2d::new(c, c, 1, 0, 1, vb.pp("proj"))?,
        })
    }
}

impl Module for AttentionBlock {
    /// `x` [B, T, C, H, W] → same shape.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let n = b * t;
        let frames = x.reshape((n, c, h, w))?;
        let qkv = self.to_qkv.forward(&self.norm.forward(&frames)?)?.reshape((n, 3 * c, h * w))?;
        let qkv = qkv.to_dtype(DType::F32)?;
        // q, k, v = channel thirds, each [N, C, HW]
        let (q, k, v) = (qkv.narrow(1, 0, c)?, qkv.narrow(1, c, c)?, qkv.narrow(1, 2 * c, c)?);
        let scores = (q.transpose(1, 2)?.matmul(&k)? / (c as f64).sqrt())?;
        let attn = candle_nn::ops::softmax_last_dim(&scores)?;
        // out[c, i] = Σ_j v[c, j] · attn[i, j]
        let out = v.matmul(&attn.transpose(1, 2)?)?.to_dtype(x.dtype())?.reshape((n, c, h, w))?;
        self.proj.forward(&out)?.reshape((b, t, c, h, w))? + x
    }
}

impl Resumable for AttentionBlock {
    /// Per frame: nothing carries over.
    fn forward_cached(&self, x: &Tensor, _cache: &mut FeatCache) -> Result<Tensor> {
        self.forward(x)
    }
}
