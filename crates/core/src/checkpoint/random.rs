//! [`RandomBackend`]: seeded, order-independent random weights for full-size runs without files.

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

/// Tensors at least this large are filled by several threads.
const PARALLEL_ELEMS: usize = 1 << 20;

/// Serves deterministic random weights: the value of every element depends only on the seed,
/// the key and the element index, so results do not depend on construction order or device.
///
/// Rule (z ~ N(0, 1), drawn by Box–Muller from a counter-based SplitMix64 stream seeded with the
/// seed and the FNV-1a hash of the key):
/// - tensors of rank ≥ 2 (linear, conv, embedding weights, modulation tables):
///   `z / sqrt(fan_in)` with `fan_in` = product of all dims but the first,
/// - rank ≤ 1 whose key ends in `bias`: `0.02 · z`,
/// - other rank ≤ 1 (norm weights, scalars): `1 + 0.1 · z`,
/// - integer dtypes: zeros.
///
/// Values are drawn in f32 on the host, cast to the requested dtype and moved to the device.
/// `contains_tensor` answers `true`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RandomBackend {
    seed: u64,
}

impl RandomBackend {
    /// A backend drawing from `seed`.
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }

    /// A `VarBuilder` reading from this backend.
    pub fn var_builder(self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self), dtype, device.clone())
    }

    /// The tensor this backend serves for `key` (see the type docs for the rule).
    pub fn tensor(&self, key: &str, shape: &Shape, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
        if dtype.is_int() {
            return Tensor::zeros(shape, dtype, device);
        }
        let dims = shape.dims();
        let n = shape.elem_count();
        let (scale, shift) = if dims.len() >= 2 {
            let fan_in = n / dims[0].max(1);
            (1.0 / (fan_in.max(1) as f32).sqrt(), 0.0)
        } else if key.ends_with("bias") {
            (0.02, 0.0)
        } else {
            (0.1, 1.0)
        };
        let stream = splitmix64(self.seed) ^ fnv1a64(key.as_bytes());
        let mut values = vec![0f32; n];
        let threads = if n >= PARALLEL_ELEMS { std::thread::available_parallelism().map_or(1, usize::from) } else { 1 };
        // even chunk length, so every chunk starts on a Box–Muller pair
        let chunk = n.div_ceil(threads).div_ceil(2).max(1) * 2;
        std::thread::scope(|scope| {
            for (i, part) in values.chunks_mut(chunk).enumerate() {
                let first = i * chunk;
                scope.spawn(move || fill_normal(part, stream, first, scale, shift));
            }
        });
        Tensor::from_vec(values, shape, &Device::Cpu)?.to_dtype(dtype)?.to_device(device)
    }
}

/// Fills `out` with `shift + scale · z` for elements `first..`, where element `2k` / `2k + 1`
/// are the cosine / sine halves of Box–Muller pair `k` of `stream`.
fn fill_normal(out: &mut [f32], stream: u64, first: usize, scale: f32, shift: f32) {
    for (j, pair) in out.chunks_mut(2).enumerate() {
        let k = ((first / 2 + j) as u64).wrapping_mul(2);
        let u1 = unit(splitmix64(stream.wrapping_add(k)));
        let u2 = unit(splitmix64(stream.wrapping_add(k + 1)));
        let r = (-2.0 * (1.0 - u1).ln()).sqrt();
        let theta = std::f64::consts::TAU * u2;
        pair[0] = shift + scale * (r * theta.cos()) as f32;
        if let Some(second) = pair.get_mut(1) {
            *second = shift + scale * (r * theta.sin()) as f32;
        }
    }
}

/// Uniform in [0, 1) from the top 53 bits.
fn unit(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

impl SimpleBackend for RandomBackend {
    fn get(&self, shape: Shape, name: &str, _: Init, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
        self.tensor(name, &shape, dtype, device)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("RandomBackend needs a shape for `{name}`; use `get`")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunking_does_not_change_values() {
        let stream = 42;
        let mut whole = vec![0f32; 11];
        fill_normal(&mut whole, stream, 0, 1.0, 0.0);
        let mut parts = vec![0f32; 11];
        let (a, b) = parts.split_at_mut(4);
        fill_normal(a, stream, 0, 1.0, 0.0);
        fill_normal(b, stream, 4, 1.0, 0.0);
        assert_eq!(whole, parts);
    }

    #[test]
    fn threaded_fill_equals_one_sequential_fill() {
        let (rows, cols) = (3, PARALLEL_ELEMS / 2 + 1);
        let key = "blocks.0.ffn.0.weight";
        let t = RandomBackend::new(9).tensor(key, &(rows, cols).into(), DType::F32, &Device::Cpu).unwrap();
        let mut want = vec![0f32; rows * cols];
        let stream = splitmix64(9) ^ fnv1a64(key.as_bytes());
        fill_normal(&mut want, stream, 0, 1.0 / (cols as f32).sqrt(), 0.0);
        assert_eq!(t.flatten_all().unwrap().to_vec1::<f32>().unwrap(), want);
    }

    #[test]
    fn fnv_and_splitmix_reference_values() {
        // published FNV-1a 64 test vectors and the SplitMix64 reference sequence for seed 0
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(splitmix64(0), 0xe220_a839_7b1d_cdaf);
    }
}
