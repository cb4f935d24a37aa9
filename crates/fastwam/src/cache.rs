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

    /// The cache of the tensors `[k̃_0, ṽ_0, k̃_1, ṽ_1, …]` (the order of its [`GraphInput`]
    /// tensors).
    pub fn from_tensors(tensors: Vec<candle_core::Tensor>) -> Result<Self> {
        if !tensors.len().is_multiple_of(2) {
            candle_core::bail!("prefill cache from {} tensors: keys and values come in pairs", tensors.len());
        }
        let mut it = tensors.into_iter();
        let mut layers = Vec::new();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            layers.push(KvCache { k, v });
        }
        Ok(Self { layers })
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Tensor;

    #[test]
    fn from_tensors_pairs_keys_and_values_by_layer() {
        let t = |v: f32| Tensor::full(v, (1, 2, 3, 4), &Device::Cpu).unwrap();
        let cache = PrefillCache::from_tensors(vec![t(0.0), t(1.0), t(2.0), t(3.0)]).unwrap();
        assert_eq!(cache.num_layers(), 2);
        assert_eq!(cache.tokens().unwrap(), 3);
        let first = |x: &Tensor| x.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0];
        let l1 = cache.layer(1).unwrap();
        assert_eq!((first(&l1.k), first(&l1.v)), (2.0, 3.0));
        let e = PrefillCache::from_tensors(vec![t(0.0), t(1.0), t(2.0)]).unwrap_err().to_string();
        assert!(e.contains("3 tensors"), "{e}");
    }
}
