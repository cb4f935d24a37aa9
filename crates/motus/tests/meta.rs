//! Full-size construction on the meta path: the spec's parameter counts per expert and the exact
//! key set of docs/specs/motus.keys.tsv.

use std::collections::BTreeMap;

use candle_core::{DType, Device};
use wamachine_core::checkpoint::MetaBackend;
use wamachine_motus::{Config, Motus, VlmConfig, VlmKeys, VLM_SKIP};

const KEYS_TSV: &str = include_str!("../../../docs/specs/motus.keys.tsv");

/// key → shape of the spec's list.
fn spec_keys() -> BTreeMap<String, Vec<usize>> {
    KEYS_TSV
        .lines()
        .skip(1)
        .map(|line| {
            let mut cols = line.split('\t');
            let key = cols.next().unwrap().to_string();
            let shape = cols
                .next()
                .unwrap()
                .trim_matches(|c| c == '[' || c == ']')
                .split(", ")
                .map(|d| d.parse().unwrap())
                .collect();
            (key, shape)
        })
        .collect()
}

fn count(keys: &BTreeMap<String, Vec<usize>>, prefix: &str) -> usize {
    keys.iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, s)| s.iter().product::<usize>()).sum()
}

#[test]
fn full_size_parameter_counts_and_exact_key_set() {
    let cfg = Config::robotwin2();
    let meta = MetaBackend::new();
    let model = Motus::new(&cfg, meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    assert_eq!(wamachine_core::SplitDit::num_layers(&model), 30);
    let dit: BTreeMap<String, Vec<usize>> = meta.requests().into_iter().map(|(k, r)| (k, r.shape)).collect();

    // spec §2: per expert (the action expert's 22,528 are the pos_embedding buffer)
    assert_eq!(count(&dit, "video_model.wan_model."), 4_999_787_712);
    let buffer = "action_expert.input_encoder.pos_embedding";
    assert_eq!(dit[buffer], vec![1, 22, 1024]);
    assert_eq!(count(&dit, "action_expert.") - 22_528, 641_527_822);
    assert_eq!(count(&dit, "und_expert."), 253_493_760);
    // per coupled group
    assert_eq!(count(&dit, "video_model.wan_model.blocks.7."), 163_656_704);
    assert_eq!(count(&dit, "action_expert.blocks.7."), 20_988_928);
    assert_eq!(count(&dit, "und_expert.blocks.7."), 8_397_312);

    // the VLM keys are the VLM component's, accounted for by its own key list
    let vlm = VlmConfig::qwen3_vl_2b().keys();
    assert_eq!(cfg.vlm, VlmConfig::motus_vlm());
    assert_eq!(count(&vlm, "vlm_model."), 2_127_532_032);
    assert_eq!(count(&dit, "") + count(&vlm, "") - 22_528, 8_022_341_326);

    // exact key set with shapes: denoiser requests ∪ VLM keys = the spec's 1,989 keys, and the
    // one skip rule of the denoiser build covers exactly the VLM's
    let spec = spec_keys();
    assert_eq!(spec.len(), 1989);
    let prefix = VLM_SKIP.0.trim_end_matches('*');
    assert!(dit.keys().all(|k| !k.starts_with(prefix)));
    assert!(vlm.keys().all(|k| k.starts_with(prefix)));
    let mut all = dit.clone();
    all.extend(vlm);
    let missing: Vec<_> = spec.keys().filter(|k| !all.contains_key(*k)).collect();
    let extra: Vec<_> = all.keys().filter(|k| !spec.contains_key(*k)).collect();
    assert!(missing.is_empty() && extra.is_empty(), "not requested: {missing:?}; not in the spec: {extra:?}");
    for (key, shape) in &spec {
        assert_eq!(&all[key], shape, "{key}");
    }
}

#[test]
fn f32_modules_are_requested_in_f32() {
    // spec §7.1: time embeddings, modulation tables, norm3 and the video head stay f32 in the
    // bf16 speed path; the GEMM weights follow the model dtype
    let meta = MetaBackend::new();
    Motus::new(&Config::robotwin2(), meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    let req = meta.requests();
    for key in [
        "video_model.wan_model.time_embedding.0.weight",
        "video_model.wan_model.time_projection.1.weight",
        "video_model.wan_model.blocks.3.modulation",
        "video_model.wan_model.blocks.3.norm3.weight",
        "video_model.wan_model.head.head.weight",
        "video_model.wan_model.head.modulation",
        "action_expert.time_embedding.2.weight",
        "action_expert.time_projection.1.bias",
        "action_expert.blocks.3.modulation",
        "action_expert.decoder.modulation",
    ] {
        assert_eq!(req[key].dtype, DType::F32, "{key}");
    }
    for key in [
        "video_model.wan_model.blocks.3.self_attn.q.weight",
        "action_expert.blocks.3.wan_action_qkv",
        "und_expert.blocks.3.ffn.0.weight",
        "action_expert.decoder.action_head.0.weight",
    ] {
        assert_eq!(req[key].dtype, DType::BF16, "{key}");
    }
}
