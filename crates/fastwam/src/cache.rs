//! The video prefill K/V cache (spec §4.4): an explicit value the runtime can keep, reuse,
//! move or drop; the action expert's condition holds one.

use candle_core::{DType, Device, Result};
#[cfg(feature = "cuda")]
use wamachine_core::graphs::GraphInput;
use wamachine_core::nn::{merge_heads, KvCache};

/// `(K̃_ℓ, Ṽ_ℓ)` of every video layer ℓ, each `[B, heads, S_v, head_dim]` in the compute dtype:
/// keys after RMSNorm and RoPE, values as projected, from the t = 0 prefill pass over the final
/// video latent. Fixed for all action steps of a replan. Cloning shares the tensors.
#[derive(Clone, Debug)]
pub struct PrefillCache {
    layers: Vec<KvCache>,
}

impl PrefillCache {
    pub fn new(layers: Vec<KvCache>) -> Self {
        Self { layers }
    }

    pub fn layers(&self) -> &[KvCache] {
        &self.layers
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// Cached video tokens S_v (0 for an empty cache).
    pub fn tokens(&self) -> Result<usize> {
        self.layers.first().map_or(Ok(0), |kv| kv.k.dim(2))
    }

    /// Keys of layer ℓ with heads merged, `[B, S_v, heads·head_dim]` (the golden layout).
    pub fn merged_keys(&self, layer: usize) -> Result<candle_core::Tensor> {
        merge_heads(&self.layer(layer)?.k)
    }

    /// Values of layer ℓ with heads merged, `[B, S_v, heads·head_dim]`.
    pub fn merged_values(&self, layer: usize) -> Result<candle_core::Tensor> {
        merge_heads(&self.layer(layer)?.v)
    }

    pub fn layer(&self, layer: usize) -> Result<&KvCache> {
        self.layers.get(layer).ok_or_else(|| {
            candle_core::Error::Msg(format!("prefill cache has {} layers, no layer {layer}", self.layers.len()))
        })
    }

    /// The cache on another device / in another dtype (e.g. kept on the host between replans).
    pub fn to(&self, device: &Device, dtype: DType) -> Result<Self> {
        let layers = self
            .layers
            .iter()
            .map(|kv| {
                Ok(KvCache { k: kv.k.to_device(device)?.to_dtype(dtype)?, v: kv.v.to_device(device)?.to_dtype(dtype)? })
            })
            .collect::<Result<_>>()?;
        Ok(Self { layers })
    }

    /// Bytes held (both keys and values of every layer).
    pub fn size_in_bytes(&self) -> usize {
        self.layers.iter().map(|kv| (kv.k.elem_count() + kv.v.elem_count()) * kv.k.dtype().size_in_bytes()).sum()
    }
}

#[cfg(feature = "cuda")]
impl GraphInput for PrefillCache {
    fn tensors(&self) -> Vec<&candle_core::Tensor> {
        self.layers.tensors()
    }
    fn deep_copy(&self) -> Result<Self> {
        Ok(Self { layers: self.layers.deep_copy()? })
    }
}
