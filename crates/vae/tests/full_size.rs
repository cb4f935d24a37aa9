//! The released sizes built at no cost (`MetaBackend`): parameter counts and the exact key sets
//! and shapes of `docs/specs/wan-vae2{1,2}.keys.tsv` (spec §1).

use std::collections::BTreeMap;

use candle_core::{DType, Device};
use wamachine_core::checkpoint::MetaBackend;
use wamachine_vae::{Config, WanVae};

fn spec_keys(file: &str) -> BTreeMap<String, Vec<usize>> {
    let path = format!("{}/../../docs/specs/{file}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap();
    let mut keys = BTreeMap::new();
    for line in text.lines().skip(1).filter(|l| !l.trim().is_empty()) {
        let (key, shape) = line.split_once('\t').unwrap();
        let dims = shape.trim().trim_matches(['[', ']']).split(',').map(|d| d.trim().parse().unwrap()).collect();
        assert!(keys.insert(key.to_string(), dims).is_none(), "duplicate {key}");
    }
    keys
}

fn check(cfg: Config, tsv: &str, params: usize, tensors: usize) {
    let meta = MetaBackend::new();
    let vae = WanVae::new(&cfg, meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    assert_eq!(vae.dtype(), DType::BF16);
    let requests = meta.requests();
    let built: BTreeMap<String, Vec<usize>> = requests.iter().map(|(k, r)| (k.clone(), r.shape.clone())).collect();
    let spec = spec_keys(tsv);
    let missing: Vec<&String> = spec.keys().filter(|k| !built.contains_key(*k)).collect();
    let extra: Vec<&String> = built.keys().filter(|k| !spec.contains_key(*k)).collect();
    assert!(missing.is_empty() && extra.is_empty(), "missing {missing:?}, extra {extra:?}");
    for (key, shape) in &spec {
        assert_eq!(&built[key], shape, "{key}");
    }
    assert_eq!(built.len(), tensors);
    assert_eq!(meta.param_count(), params);
    // the RMS_norm gammas are kept in f32 on the bf16 path
    let f32_keys: Vec<&String> = requests.iter().filter(|(_, r)| r.dtype == DType::F32).map(|(k, _)| k).collect();
    assert!(
        f32_keys.iter().all(|k| k.ends_with(".gamma"))
            && f32_keys.len() == spec.keys().filter(|k| k.ends_with(".gamma")).count()
    );
    println!("{tsv}: {} tensors, {} parameters", built.len(), meta.param_count());
}

#[test]
fn wan21_full_size_matches_the_spec() {
    check(Config::wan21(), "wan-vae21.keys.tsv", 126_892_531, 194);
}

#[test]
fn wan22_full_size_matches_the_spec() {
    check(Config::wan22(), "wan-vae22.keys.tsv", 704_688_668, 196);
}
