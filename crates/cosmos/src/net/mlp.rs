//! `mlp`: `layer2(GELU_erf(layer1(y)))`, bias-free (spec §3.2).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::nn::{Activation, Linear};

use crate::config::Config;

#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    layer1: Linear,
    layer2: Linear,
}

impl Mlp {
    pub(crate) fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let (d, hidden) = (cfg.model_channels, cfg.mlp_hidden());
        Ok(Self {
            layer1: Linear::no_bias(d, hidden, vb.pp("layer1"))?,
            layer2: Linear::no_bias(hidden, d, vb.pp("layer2"))?,
        })
    }

    pub(crate) fn forward(&self, y: &Tensor) -> Result<Tensor> {
        self.layer2.forward(&Activation::GeluErf.forward(&self.layer1.forward(y)?)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    #[test]
    fn exact_gelu_between_two_linears() {
        let d = &Device::Cpu;
        let cfg = Config { model_channels: 4, num_heads: 1, mlp_ratio: 0.5, ..Config::libero_2b() };
        // layer1 [2, 4]: picks x0 and −x1; layer2 [4, 2]: row r = (r, 1)
        let mut w1 = vec![0f32; 8];
        w1[0] = 1.0;
        w1[4 + 1] = -1.0;
        let w2: Vec<f32> = (0..4).flat_map(|r| [r as f32, 1.0]).collect();
        let vb = VarBuilder::from_tensors(
            HashMap::from([
                ("layer1.weight".to_string(), Tensor::from_vec(w1, (2, 4), d).unwrap()),
                ("layer2.weight".to_string(), Tensor::from_vec(w2, (4, 2), d).unwrap()),
            ]),
            DType::F32,
            d,
        );
        let mlp = Mlp::new(&cfg, vb).unwrap();
        let mut x = vec![0f32; 4];
        x[0] = 0.7;
        x[1] = 1.5;
        let y = mlp.forward(&Tensor::from_vec(x, (1, 4), d).unwrap()).unwrap().to_vec2::<f32>().unwrap();
        // GELU_erf(0.7) = 0.35·(1 + erf(0.7/√2)) = 0.35·1.516072696; GELU_erf(−1.5) = −0.75·(1 − 0.866385597)
        let (g0, g1) = (0.35 * 1.516_072_696_f64, -0.75 * (1.0 - 0.866_385_597_f64));
        for (r, v) in y[0].iter().enumerate() {
            assert!((*v as f64 - (r as f64 * g0 + g1)).abs() < 1e-5, "row {r}: {v}");
        }
    }
}
