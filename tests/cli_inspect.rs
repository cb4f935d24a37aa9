//! `wamachine inspect` on the golden checkpoints: the right model is detected, a dropped key
//! is reported missing.

use std::collections::HashMap;

mod common;

use common::wamachine;

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/");

#[test]
fn detects_every_golden_checkpoint() {
    for (model, file) in [
        ("cosmos", "cosmos/checkpoint.pt"),
        ("cosmos", "cosmos/weights.safetensors"),
        ("fastwam", "fastwam/checkpoint.pt"),
        ("fastwam", "fastwam/weights.safetensors"),
        ("motus", "motus/mp_rank_00_model_states.pt"),
        ("motus", "motus/weights.safetensors"),
        ("vae21", "vae21/checkpoint.pth"),
        ("vae22", "vae22/checkpoint.pth"),
    ] {
        let r = wamachine(&["inspect", "--checkpoint", &format!("{GOLDEN}{file}"), "--no-keys"]);
        let out = r.output();
        assert!(r.ok(), "{file}: {out}");
        assert!(out.contains(&format!("match: {model} ")), "{file}: {out}");
        assert!(out.contains("exact key set"), "{file}: {out}");
        assert!(out.contains("tensors: ") && out.contains("dtypes: f32"), "{file}: {out}");
    }
}

#[test]
fn lists_keys_shapes_and_dtypes() {
    let r = wamachine(&["inspect", "--checkpoint", &format!("{GOLDEN}cosmos/weights.safetensors")]);
    let out = r.output();
    assert!(r.ok(), "{out}");
    let line = out.lines().find(|l| l.trim_start().starts_with("net.x_embedder.proj.1.weight")).expect("key listed");
    assert!(line.contains("f32") && line.contains("[128, 72]"), "{line}");
    assert!(out.contains("4 blocks"), "{out}");
    assert!(out.contains("differ from the full-size model"), "{out}");
}

#[test]
fn a_dropped_key_is_reported_missing() {
    let dir = tempfile::tempdir().unwrap();
    let mut tensors: HashMap<String, candle_core::Tensor> =
        candle_core::safetensors::load(format!("{GOLDEN}fastwam/weights.safetensors"), &candle_core::Device::Cpu)
            .unwrap();
    let dropped = "mot.mixtures.action.blocks.2.cross_attn.k.weight";
    assert!(tensors.remove(dropped).is_some());
    let path = dir.path().join("dropped.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let r = wamachine(&["inspect", "--checkpoint", path.to_str().unwrap(), "--no-keys"]);
    let out = r.output();
    assert!(!r.ok(), "not an exact match: {out}");
    assert!(out.contains("match: closest is fastwam"), "{out}");
    assert!(out.contains("1 missing, 0 unexpected"), "{out}");
    let missing = out.split("missing (1):").nth(1).expect("missing list");
    assert!(missing.trim_start().starts_with(dropped), "{out}");
}
