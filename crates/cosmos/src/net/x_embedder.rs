//! `x_embedder`: 1×2×2 patchify (channel slowest) + bias-free linear (spec §3.1 steps 2–3).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{patchify, Linear, Patch};

use crate::config::Config;

/// `PatchEmbed`: `Sequential(Rearrange, Linear)`, so the linear is `proj.1`.
#[derive(Clone, Debug)]
pub(crate) struct PatchEmbed {
    proj: Linear,
    patch: Patch,
}

impl PatchEmbed {
    pub(crate) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let proj = Linear::no_bias(cfg.patch_in_features(), cfg.model_channels, vb.pp("proj").pp("1"))?;
        Ok(Self { proj, patch: patch(cfg) })
    }

    /// `[B, C+2, T, H, W]` → `h_0` `[B, T, H/p, W/p, D]`; feature index `f = c·4 + m·2 + n`.
    pub(crate) fn forward(&self, xin: &Tensor) -> Result<Tensor> {
        self.proj.forward(&patchify(xin, self.patch)?)
    }
}

/// The patch `(p_t, p, p)` of a config.
pub(crate) fn patch(cfg: &Config) -> Patch {
    Patch { t: cfg.patch_temporal, h: cfg.patch_spatial, w: cfg.patch_spatial }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// With W = identity rows picking features, h_0 lists each patch's inputs in c·4 + m·2 + n order.
    #[test]
    fn channel_slowest_feature_order() {
        let cfg = Config { in_channels: 1, model_channels: 12, num_heads: 1, ..Config::libero_2b() };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let pe = PatchEmbed::new(&cfg, vb).unwrap();
        varmap.data().lock().unwrap()["proj.1.weight"]
            .set(&Tensor::eye(12, DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        // input [1, 3, 1, 2, 2]: value 100c + 10m + n
        let v: Vec<f32> =
            (0..3).flat_map(|c| (0..2).flat_map(move |m| (0..2).map(move |n| (100 * c + 10 * m + n) as f32))).collect();
        let x = Tensor::from_vec(v, (1, 3, 1, 2, 2), &Device::Cpu).unwrap();
        let h = pe.forward(&x).unwrap();
        assert_eq!(h.dims(), &[1, 1, 1, 1, 12]);
        let f = h.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(f, vec![0., 1., 10., 11., 100., 101., 110., 111., 200., 201., 210., 211.]);
    }
}
