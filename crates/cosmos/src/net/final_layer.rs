//! `final_layer`: LayerNorm + AdaLN (shift, scale) + linear to the patch outputs (spec §3.3).

use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use wamachine_core::nn::{layer_norm_modulate, Linear};

use super::t_embedder::TimeEmbedding;
use super::EPS;
use crate::config::Config;

/// `adaln_modulation`: `Sequential(SiLU, Linear(D→r), Linear(r→2D))` (index 0 has no
/// parameters; SiLU(e) is computed once per forward in [`TimeEmbedding::emb_silu`]). The
/// blocks' modulations run as one table ([`super::adaln::AdaLnTable`]).
#[derive(Clone, Debug)]
struct AdaLnModulation {
    down: Linear,
    up: Linear,
}

impl AdaLnModulation {
    fn new(cfg: &Config, chunks: usize, vb: VarBuilder) -> Result<Self> {
        let (d, r) = (cfg.model_channels, cfg.adaln_lora_dim);
        Ok(Self { down: Linear::no_bias(d, r, vb.pp("1"))?, up: Linear::no_bias(r, chunks * d, vb.pp("2"))? })
    }

    /// `U·(V·SiLU(e))` `[B, T, k·D]`, before the AdaLN-LoRA term is added.
    fn forward(&self, emb_silu: &Tensor) -> Result<Tensor> {
        self.up.forward(&self.down.forward(emb_silu)?)
    }
}

/// `raw + lora` split into `k` vectors `[B, T, 1, 1, D]` (shift, scale) that broadcast over the
/// tokens of their latent frame.
fn modulation_chunks(raw: &Tensor, lora: &Tensor, k: usize) -> Result<Vec<Tensor>> {
    (raw + lora)?.chunk(k, D::Minus1)?.into_iter().map(|c| c.unsqueeze(2)?.unsqueeze(2)).collect()
}

#[derive(Clone, Debug)]
pub(crate) struct FinalLayer {
    linear: Linear,
    adaln_modulation: AdaLnModulation,
}

impl FinalLayer {
    pub(crate) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            linear: Linear::no_bias(cfg.model_channels, cfg.patch_out_features(), vb.pp("linear"))?,
            adaln_modulation: AdaLnModulation::new(cfg, 2, vb.pp("adaln_modulation"))?,
        })
    }

    /// `h_L` `[B, T, Hp, Wp, D]` → patch outputs `[B, T, Hp, Wp, p²·C]`, ordered (p1, p2, c).
    /// The modulation adds the first 2D channels of the AdaLN-LoRA term.
    pub(crate) fn forward(&self, x: &Tensor, time: &TimeEmbedding) -> Result<Tensor> {
        let d = x.dim(D::Minus1)?;
        let raw = self.adaln_modulation.forward(&time.emb_silu)?;
        let m = modulation_chunks(&raw, &time.adaln_lora.narrow(D::Minus1, 0, 2 * d)?, 2)?;
        self.linear.forward(&layer_norm_modulate(x, &m[0], &m[1], EPS)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    /// Zero LoRA-path weights: the modulation is the first 2D channels of the AdaLN-LoRA term
    /// (shift ½, scale 1; the gate third is ignored): out = W·(2·LN(x) + ½).
    #[test]
    fn shift_scale_from_lora_then_linear() {
        let d = &Device::Cpu;
        let cfg = Config { model_channels: 4, num_heads: 1, adaln_lora_dim: 1, out_channels: 1, ..Config::libero_2b() };
        let vb = VarBuilder::from_tensors(
            HashMap::from([
                ("linear.weight".to_string(), Tensor::eye(4, DType::F32, d).unwrap()),
                ("adaln_modulation.1.weight".to_string(), Tensor::zeros((1, 4), DType::F32, d).unwrap()),
                ("adaln_modulation.2.weight".to_string(), Tensor::zeros((8, 1), DType::F32, d).unwrap()),
            ]),
            DType::F32,
            d,
        );
        let fl = FinalLayer::new(&cfg, vb).unwrap();
        let lora: Vec<f32> = [0.5f32; 4].into_iter().chain([1.0; 4]).chain([100.0; 4]).collect();
        let zeros = Tensor::zeros((1, 1, 4), DType::F32, d).unwrap();
        let time = TimeEmbedding {
            sinusoid: zeros.clone(),
            emb: zeros.clone(),
            emb_silu: zeros,
            adaln_lora: Tensor::from_vec(lora, (1, 1, 12), d).unwrap(),
        };
        let x = Tensor::new(&[1f32, 2., 3., 4.], d).unwrap().reshape((1, 1, 1, 1, 4)).unwrap();
        let out = fl.forward(&x, &time).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let sd = (1.25f64 + 1e-6).sqrt();
        for (o, xi) in out.iter().zip([1.0, 2.0, 3.0, 4.0]) {
            assert!((*o as f64 - (2.0 * (xi - 2.5) / sd + 0.5)).abs() < 1e-6, "{o}");
        }
    }
}
