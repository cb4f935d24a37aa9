//! The dtype convention of the crate and the linear layer that implements it.
//!
//! Weights of the matmuls (every `Linear`, the patch embedding) are held in the *compute dtype*
//! chosen at load time (f32 for the reference path, bf16 for the speed path); the residual
//! stream `h`, LayerNorm statistics, the modulation tables and time embeddings, RoPE tables and
//! the solver latents stay in f32 ([`STREAM_DTYPE`]). A [`Linear`] casts its input to the weight
//! dtype; callers cast results back to f32 where they enter the residual stream.

use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

/// Dtype of the residual stream, the modulation and time tables and the model outputs.
pub const STREAM_DTYPE: DType = DType::F32;

/// `y = x Wᵀ + b`, `W` stored `[out, in]`; the input is cast to the weight dtype.
#[derive(Clone, Debug)]
pub struct Linear {
    inner: candle_nn::Linear,
}

impl Linear {
    /// Reads `weight [out, in]` and `bias [out]` from `vb`.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = vb.get(out_dim, "bias")?;
        Ok(Self::from_weights(weight, bias))
    }

    /// The linears under `vbs` (each `weight [out, in]`, `bias [out]`) stacked into one
    /// `[Σ out, in]` ([`wamachine_core::nn::linear::stacked`]): one GEMM for projections of the
    /// same input (q/k/v).
    pub fn stacked(in_dim: usize, out_dim: usize, vbs: &[VarBuilder]) -> Result<Self> {
        let parts =
            vbs.iter().map(|vb| Ok(Self::new(in_dim, out_dim, vb.clone())?.inner)).collect::<Result<Vec<_>>>()?;
        Ok(Self { inner: wamachine_core::nn::linear::stacked(&parts)? })
    }

    /// Output rows `start..start + len` as a linear of their own (views, no copy).
    pub fn rows(&self, start: usize, len: usize) -> Result<Self> {
        Ok(Self { inner: wamachine_core::nn::linear::rows(&self.inner, start, len)? })
    }

    pub fn from_weights(weight: Tensor, bias: Tensor) -> Self {
        Self { inner: candle_nn::Linear::new(weight, Some(bias)) }
    }

    /// The compute dtype (dtype of the weight).
    pub fn dtype(&self) -> DType {
        self.inner.weight().dtype()
    }

    /// `x Wᵀ + b` ([`wamachine_core::nn::linear`]: candle-nn's linear on the CPU, a fused bias
    /// add on CUDA).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        wamachine_core::nn::linear(&x.to_dtype(self.dtype())?, self.inner.weight(), self.inner.bias())
    }

    /// `act(x Wᵀ + b)` (bias and activation fused on CUDA).
    pub fn forward_act(&self, x: &Tensor, act: wamachine_core::nn::Activation) -> Result<Tensor> {
        wamachine_core::nn::linear_act(&x.to_dtype(self.dtype())?, self.inner.weight(), self.inner.bias(), Some(act))
    }
}
