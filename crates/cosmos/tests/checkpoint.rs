//! Full-size construction on the meta path (parameter count, exact key set of the spec's key
//! list) and strict loading of the official checkpoint format.

use std::collections::{BTreeSet, HashMap};

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::{KeyMap, MetaBackend};
use wamachine_core::golden::Golden;
use wamachine_core::SplitDit;
use wamachine_cosmos::{Config, CosmosDit, DitInput, LoadError};

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/cosmos");
const KEYS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/specs/cosmos-policy-keys.tsv");

/// The documented skips (CONVENTIONS.md, spec §7), by name pattern, with their counts at full
/// size: TransformerEngine extra state (28·4 + 1), training counters, recomputed RoPE buffers.
const SKIPS: [(&str, usize); 3] = [("._extra_state", 113), ("accum_", 4), ("pos_embedder.", 3)];

fn skip_of(key: &str) -> Option<&'static str> {
    let key = key.strip_prefix("net.").unwrap();
    SKIPS.iter().map(|(p, _)| *p).find(|p| if p.starts_with('.') { key.ends_with(p) } else { key.starts_with(p) })
}

#[test]
fn full_size_meta_param_count_and_exact_key_set() {
    let meta = MetaBackend::new();
    CosmosDit::new(&Config::libero_2b(), meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    assert_eq!(meta.param_count(), 1_956_413_440);
    let requests = meta.requests();
    let per_block: usize =
        requests.iter().filter(|(k, _)| k.starts_with("blocks.0.")).map(|(_, r)| r.elem_count()).sum();
    assert_eq!(per_block, 69_206_528);

    let text = std::fs::read_to_string(KEYS).unwrap();
    let rows: Vec<(&str, &str)> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let mut cols = l.split('\t');
            (cols.next().unwrap(), cols.next().unwrap())
        })
        .collect();
    assert_eq!(rows.len(), 687);
    let mut skipped: HashMap<&str, usize> = HashMap::new();
    let mut expected = BTreeSet::new();
    for (key, shape) in &rows {
        match skip_of(key) {
            Some(p) => *skipped.entry(p).or_default() += 1,
            None => {
                let model_key = key.strip_prefix("net.").unwrap().to_string();
                let dims: Vec<usize> = shape.split('x').map(|d| d.parse().unwrap()).collect();
                assert_eq!(requests[&model_key].shape, dims, "{model_key}");
                expected.insert(model_key);
            }
        }
    }
    for (pattern, count) in SKIPS {
        assert_eq!(skipped[pattern], count, "skips of `{pattern}`");
    }
    let got: BTreeSet<String> = requests.keys().cloned().collect();
    assert_eq!(got, expected);
    // the core key map applies exactly these skips
    let map = KeyMap::cosmos_policy();
    for (key, _) in &rows {
        assert_eq!(map.map_key(key).is_none(), skip_of(key).is_some(), "{key}");
    }
}

fn golden_model(file: &str) -> CosmosDit {
    let golden = Golden::open(GOLDEN).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    CosmosDit::load(&cfg, format!("{GOLDEN}/{file}"), DType::F32, &Device::Cpu).unwrap()
}

/// The official torch pickle and the safetensors copy give the same model, bit for bit.
#[test]
fn torch_pickle_and_safetensors_agree() {
    let golden = Golden::open(GOLDEN).unwrap();
    let t = |n: &str| golden.tensor(n).unwrap().clone();
    let outs: Vec<Vec<f32>> = ["checkpoint.pt", "weights.safetensors"]
        .iter()
        .map(|f| {
            let dit = golden_model(f);
            let cond = dit
                .prepare(&t("dit.in.crossattn_emb"), &t("dit.in.condition_mask"), Some(&t("dit.in.padding_mask")))
                .unwrap();
            let out = dit.forward(&DitInput { x: t("dit.in.x"), timesteps: t("dit.in.timesteps") }, &cond).unwrap();
            out.flatten_all().unwrap().to_vec1().unwrap()
        })
        .collect();
    assert_eq!(outs[0], outs[1]);
}

/// A checkpoint with one key dropped, one reshaped and one extra: the error names all three.
#[test]
fn strict_loading_names_bad_keys() {
    let mut tensors = candle_core::safetensors::load(format!("{GOLDEN}/weights.safetensors"), &Device::Cpu).unwrap();
    tensors.remove("net.blocks.1.mlp.layer1.weight").unwrap();
    let k = tensors["net.blocks.2.cross_attn.k_proj.weight"].t().unwrap().contiguous().unwrap();
    tensors.insert("net.blocks.2.cross_attn.k_proj.weight".into(), k);
    tensors.insert("net.blocks.3.mlp.layer3.weight".into(), Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap());
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let cfg = Config::from_golden_json(Golden::open(GOLDEN).unwrap().config()).unwrap();
    let err = match CosmosDit::load(&cfg, &path, DType::F32, &Device::Cpu) {
        Err(LoadError::Checkpoint(e)) => e.to_string(),
        Err(e) => panic!("not a checkpoint error: {e}"),
        Ok(_) => panic!("a broken checkpoint loaded"),
    };
    assert!(err.contains("1 missing key: `blocks.1.mlp.layer1.weight`"), "{err}");
    assert!(
        err.contains("shape mismatch for `blocks.2.cross_attn.k_proj.weight`: expected [128, 64], found [64, 128]"),
        "{err}"
    );
    assert!(err.contains("1 unexpected key: `blocks.3.mlp.layer3.weight`"), "{err}");
    // an invalid config is reported as such, before the checkpoint is read
    let bad = Config { num_heads: 5, ..cfg };
    assert!(matches!(CosmosDit::load(&bad, &path, DType::F32, &Device::Cpu), Err(LoadError::Config(_))));
}
