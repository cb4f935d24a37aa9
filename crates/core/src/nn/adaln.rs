//! AdaLN modulation and gated residuals.

use candle_core::{Result, Tensor};

/// `x·(1 + scale) + shift`, broadcasting `shift`/`scale` over the token axes.
pub fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    x.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)
}

/// `h + gate·y`, broadcasting `gate` over the token axes.
pub fn gated_add(h: &Tensor, gate: &Tensor, y: &Tensor) -> Result<Tensor> {
    h + y.broadcast_mul(gate)?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn modulate_and_gate_broadcast_per_row() {
        let d = &Device::Cpu;
        let x = Tensor::new(&[[1f32, 2.], [3., 4.]], d).unwrap();
        let shift = Tensor::new(&[[0.5f32, -0.5]], d).unwrap();
        let scale = Tensor::new(&[[1f32, 0.]], d).unwrap();
        let y = modulate(&x, &shift, &scale).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(y, vec![vec![2.5, 1.5], vec![6.5, 3.5]]);
        let g = gated_add(&x, &Tensor::new(&[[2f32, 0.]], d).unwrap(), &x).unwrap();
        assert_eq!(g.to_vec2::<f32>().unwrap(), vec![vec![3., 2.], vec![9., 4.]]);
    }
}
