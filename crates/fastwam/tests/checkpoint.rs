//! Checkpoint layout: the full-size key set and parameter counts on the meta path (spec §7.3,
//! docs/specs/fast-wam-idm.keys.tsv), strict loading errors, and the two golden files (the
//! released torch payload and its flattened safetensors) giving the same model.

mod common;

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use common::{bits, GOLDEN};
use wamachine_core::checkpoint::{CheckpointError, MetaBackend};
use wamachine_core::golden::Golden;
use wamachine_core::SplitDit;
use wamachine_fastwam::{Config, FastWam, StepInput};

const KEYS_TSV: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/specs/fast-wam-idm.keys.tsv");

#[test]
fn full_size_meta_build_has_the_spec_keys_and_counts() {
    let meta = MetaBackend::new();
    FastWam::new(&Config::libero(), meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    let got: BTreeMap<String, Vec<usize>> = meta.requests().into_iter().map(|(k, r)| (k, r.shape)).collect();
    // the spec's list, no skips: Fast-WAM stores no buffers (RoPE tables are computed)
    let text = std::fs::read_to_string(KEYS_TSV).unwrap();
    let want: BTreeMap<String, Vec<usize>> = text
        .lines()
        .skip(1)
        .map(|line| {
            let (key, shape) = line.split_once('\t').unwrap();
            let dims =
                shape.trim_matches(|c| c == '[' || c == ']').split(',').map(|d| d.trim().parse().unwrap()).collect();
            (key.to_string(), dims)
        })
        .collect();
    assert_eq!(want.len(), 1651);
    let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(missing.is_empty() && extra.is_empty(), "missing {missing:?}, extra {extra:?}");
    assert_eq!(got, want, "shapes");
    let count = |prefix: &str| {
        got.iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>()
    };
    assert_eq!(count("mot.mixtures.video."), 4_999_787_712);
    assert_eq!(count("mot.mixtures.action."), 1_020_886_023);
    assert_eq!(count("proprio_encoder."), 36_864);
    assert_eq!(meta.param_count(), 6_020_710_599);
    println!(
        "full size: video 4,999,787,712 + action 1,020,886,023 + proprio 36,864 = {} params, {} keys",
        meta.param_count(),
        got.len()
    );
}

#[test]
fn strict_loading_names_missing_mis_shaped_and_unexpected_keys() {
    let golden = Golden::open(GOLDEN).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let mut weights = candle_core::safetensors::load(format!("{GOLDEN}/weights.safetensors"), &Device::Cpu).unwrap();
    let dropped = "mot.mixtures.video.blocks.1.ffn.0.bias";
    let reshaped = "mot.mixtures.action.blocks.3.self_attn.q.weight";
    assert!(weights.remove(dropped).is_some());
    let w = weights[reshaped].clone();
    weights.insert(reshaped.to_string(), w.reshape((32, 64)).unwrap());
    weights.insert(
        "mot.mixtures.video.blocks.4.modulation".to_string(),
        Tensor::zeros((1, 6, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broken.safetensors");
    candle_core::safetensors::save(&weights, &path).unwrap();
    let err = FastWam::load(&cfg, &path, DType::F32, &Device::Cpu).unwrap_err();
    let msg = err.to_string();
    println!("{msg}");
    assert!(matches!(err, CheckpointError::Mismatch { .. }), "{msg}");
    for needle in [dropped, reshaped, "[64, 32]", "[32, 64]", "mot.mixtures.video.blocks.4.modulation"] {
        assert!(msg.contains(needle), "`{needle}` not in: {msg}");
    }
}

#[test]
fn torch_payload_and_safetensors_load_the_same_model() {
    let golden = Golden::open(GOLDEN).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let from_pt = FastWam::load(&cfg, format!("{GOLDEN}/checkpoint.pt"), DType::F32, &Device::Cpu).unwrap();
    let from_st = FastWam::load(&cfg, format!("{GOLDEN}/weights.safetensors"), DType::F32, &Device::Cpu).unwrap();
    let text = golden.tensor("in.context_text").unwrap();
    let proprio = golden.tensor("in.proprio").unwrap();
    let x = golden.tensor("video.x").unwrap();
    let run = |m: &FastWam| {
        let ctx = m.context(text, proprio).unwrap();
        let cond = m.video_condition(&ctx, (3, 4, 8)).unwrap();
        m.video().forward(&StepInput { latent: x.clone(), t: 500.0 }, &cond).unwrap()
    };
    assert_eq!(bits(&run(&from_pt)), bits(&run(&from_st)));
}
