//! Shared helpers of the integration tests: the golden model and its recorded inputs.
#![allow(dead_code)] // each test crate uses its own subset

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::Golden;
use wamachine_motus::{load, Condition, Config, Motus, MotusInput, VlmFeatures};

pub const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/motus");

pub fn golden() -> Golden {
    Golden::open(GOLDEN).unwrap()
}

pub fn golden_config() -> Config {
    Config::from_golden_json(golden().config()).unwrap()
}

/// The golden model from the official-layout file, in `dtype`.
pub fn golden_model(dtype: DType) -> Motus {
    load(&golden_config(), format!("{GOLDEN}/mp_rank_00_model_states.pt"), dtype, &Device::Cpu).unwrap()
}

/// The condition and single-forward input the goldens record.
pub fn golden_call(model: &Motus) -> (Condition, MotusInput) {
    let g = golden();
    let get = |n: &str| g.tensor(n).unwrap().clone();
    let vlm = VlmFeatures::new(get("vlm.last_hidden")).unwrap();
    let text = Arc::new(model.text_context(&get("in.t5_emb")).unwrap());
    let video = get("in.video_latent");
    let cond = model.condition(&vlm, text, &get("in.state"), &get("in.cond_latent"), video.dim(2).unwrap()).unwrap();
    let input = MotusInput { video, action: get("in.action_latent"), t_video: 700.0, t_action: 700.0 };
    (cond, input)
}

/// Bitwise equality of two tensors (same shape, dtype and every bit).
pub fn assert_bitwise(a: &Tensor, b: &Tensor, what: &str) {
    assert_eq!(a.dims(), b.dims(), "{what}: shapes");
    assert_eq!(a.dtype(), b.dtype(), "{what}: dtypes");
    let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let same = a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits());
    assert!(same, "{what}: not bit-identical");
}

/// L2-relative error ‖a − b‖ / ‖b‖.
pub fn rel_l2(a: &Tensor, b: &Tensor) -> f64 {
    let (_, rel) = wamachine_core::golden::compare(a, b).unwrap();
    rel
}
