//! Strict loading: every dropped, reshaped or extra key is named.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::Golden;
use wamachine_qwen3vl::{load, Config};

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/qwen3vl");

#[test]
fn strict_errors_name_the_keys() {
    let cfg = Config::from_golden_json(Golden::open(GOLDEN).unwrap().config()).unwrap();
    let path = format!("{GOLDEN}/weights.safetensors");
    load(&cfg, &path, DType::F32, &Device::Cpu).unwrap();

    let mut t: HashMap<String, Tensor> = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let dropped = "model.visual.deepstack_merger_list.1.norm.bias";
    let reshaped = "model.language_model.layers.2.self_attn.k_norm.weight";
    t.remove(dropped).unwrap();
    let k = t[reshaped].clone();
    t.insert(reshaped.into(), k.reshape((4, 4)).unwrap());
    t.insert("model.visual.blocks.9.norm1.weight".into(), Tensor::zeros(32, DType::F32, &Device::Cpu).unwrap());
    // the tied lm_head of an HF file is skipped by name, not an error
    t.insert("lm_head.weight".into(), t["model.language_model.embed_tokens.weight"].clone());
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.safetensors");
    candle_core::safetensors::save(&t, &bad).unwrap();
    let err = load(&cfg, &bad, DType::F32, &Device::Cpu).unwrap_err().to_string();
    assert!(err.contains(&format!("1 missing key: `{dropped}`")), "{err}");
    assert!(err.contains(&format!("shape mismatch for `{reshaped}`: expected [16], found [4, 4]")), "{err}");
    assert!(err.contains("model.visual.blocks.9.norm1.weight"), "{err}");
    assert!(!err.contains("lm_head"), "{err}");
}
