//! Full size on the meta path: the spec's parameter count and the exact `vlm_model.*` key set of
//! docs/specs/motus.keys.tsv (the same tensors under HF names).

use std::collections::BTreeMap;

use candle_core::{DType, Device};
use wamachine_core::checkpoint::MetaBackend;
use wamachine_qwen3vl::{Config, Qwen3VL};

const KEYS_TSV: &str = include_str!("../../../docs/specs/motus.keys.tsv");

#[test]
fn full_size_parameter_count_and_key_set() {
    let meta = MetaBackend::new();
    Qwen3VL::new(&Config::qwen3_vl_2b(), meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    assert_eq!(meta.param_count(), 2_127_532_032);
    let got: BTreeMap<String, Vec<usize>> = meta.requests().into_iter().map(|(k, r)| (k, r.shape)).collect();
    let spec: BTreeMap<String, Vec<usize>> = KEYS_TSV
        .lines()
        .skip(1)
        .filter_map(|line| {
            let mut cols = line.split('\t');
            let key = cols.next()?.strip_prefix("vlm_model.")?.to_string();
            let shape =
                cols.next()?.trim_matches(|c| c == '[' || c == ']').split(", ").map(|d| d.parse().unwrap()).collect();
            Some((key, shape))
        })
        .collect();
    assert_eq!(spec.len(), 625);
    assert_eq!(got, spec);
    // vision 24 blocks + 3 DeepStack mergers, text 28 layers
    let count =
        |p: &str| got.iter().filter(|(k, _)| k.starts_with(p)).map(|(_, s)| s.iter().product::<usize>()).sum::<usize>();
    assert_eq!(count("model.visual.") + count("model.language_model."), 2_127_532_032);
    assert_eq!(count("model.language_model.embed_tokens."), 151_936 * 2048);
}
