//! Random weights drawn on the GPU, so the full-size models build in milliseconds.

use anyhow::Result;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

/// [`wamachine_core::checkpoint::RandomBackend`]'s scale rule (rank ≥ 2: `z/√fan_in`; bias:
/// `0.02·z`; other rank ≤ 1: `1 + 0.1·z`), drawn by cuRAND on the GPU in construction order
/// from the device seed: gigabytes of weights in milliseconds, no host traffic.
struct DeviceRandom;

impl SimpleBackend for DeviceRandom {
    fn get(&self, shape: Shape, name: &str, _: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if dtype.is_int() {
            return Tensor::zeros(shape, dtype, dev);
        }
        let dims = shape.dims();
        let n = shape.elem_count();
        let (scale, shift) = if dims.len() >= 2 {
            (1.0 / ((n / dims[0].max(1)).max(1) as f64).sqrt(), 0.0)
        } else if name.ends_with("bias") {
            (0.02, 0.0)
        } else {
            (0.1, 1.0)
        };
        Tensor::randn(0f32, 1f32, shape, dev)?.affine(scale, shift)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("DeviceRandom needs a shape for `{name}`")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// bf16 weights from [`DeviceRandom`], drawn from the device seed `seed`.
pub fn device_vb(dev: &Device, seed: u64) -> Result<VarBuilder<'static>> {
    dev.set_seed(seed)?;
    Ok(VarBuilder::from_backend(Box::new(DeviceRandom), DType::BF16, dev.clone()))
}
