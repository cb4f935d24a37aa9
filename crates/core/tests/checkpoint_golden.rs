//! The torch.save pickle path on the golden checkpoint files: every tensor must equal its
//! `weights.safetensors` twin bitwise (same keys, dtypes, shapes, values). The twins are read
//! with candle's own safetensors loader, independent of the code under test.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::{Checkpoint, Format, KeyMap, StoredDtype};

fn golden(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden").join(rel)
}

/// The twin, read by candle (not by the code under test).
fn twin(rel: &str) -> BTreeMap<String, Tensor> {
    candle_core::safetensors::load(golden(rel), &Device::Cpu).unwrap().into_iter().collect()
}

/// Little-endian bytes of a tensor, through candle's typed accessors.
fn bits(t: &Tensor) -> Vec<u8> {
    let t = t.flatten_all().unwrap();
    match t.dtype() {
        DType::F32 => t.to_vec1::<f32>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::F64 => t.to_vec1::<f64>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::I64 => t.to_vec1::<i64>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect(),
        DType::U8 => t.to_vec1::<u8>().unwrap(),
        other => panic!("unexpected dtype {other:?} in a golden file"),
    }
}

/// Asserts that `ckpt` serves exactly the keys of `expected` (after `rename`), each with the
/// same dtype, shape and bits.
fn assert_same(ckpt: &Checkpoint, expected: &BTreeMap<String, Tensor>) {
    let got: BTreeSet<&str> = ckpt.keys().collect();
    let want: BTreeSet<&str> = expected.keys().map(String::as_str).collect();
    assert_eq!(
        got.symmetric_difference(&want).collect::<Vec<_>>(),
        Vec::<&&str>::new(),
        "{}: key sets differ",
        ckpt.file()
    );
    for (key, want) in expected {
        let info = ckpt.info(key).unwrap();
        assert_eq!(info.dtype, StoredDtype::Candle(want.dtype()), "{key}");
        assert_eq!(info.shape, want.dims(), "{key}");
        let got = ckpt.get(key, &Device::Cpu).unwrap();
        assert_eq!(got.dtype(), want.dtype(), "{key}");
        assert_eq!(got.dims(), want.dims(), "{key}");
        assert_eq!(bits(&got), bits(want), "{key}: values differ");
        assert_eq!(ckpt.raw_bytes(key).unwrap(), bits(want), "{key}: raw bytes differ");
    }
}

#[test]
fn cosmos_flat_pickle_with_extra_state_and_counters() {
    let want = twin("cosmos/weights.safetensors");
    let ckpt = Checkpoint::open(golden("cosmos/checkpoint.pt")).unwrap();
    assert_eq!(ckpt.format(), Format::TorchZip);
    assert_eq!(ckpt.len(), 111);
    assert!(ckpt.skipped().is_empty(), "{:?}", ckpt.skipped());
    assert_same(&ckpt, &want);

    let dtype_of = |key: &str| ckpt.info(key).unwrap().clone();
    let extra: Vec<&str> = ckpt.keys().filter(|k| k.ends_with("._extra_state")).collect();
    assert_eq!(extra.len(), 17);
    for key in extra {
        assert_eq!(dtype_of(key).dtype, StoredDtype::Candle(DType::U8), "{key}");
        assert_eq!(dtype_of(key).shape, vec![0], "{key}");
    }
    for key in ["net.accum_iteration", "net.accum_image_sample_counter", "net.accum_video_sample_counter"] {
        assert_eq!(dtype_of(key).dtype, StoredDtype::Candle(DType::I64), "{key}");
        assert_eq!(dtype_of(key).shape, Vec::<usize>::new(), "{key} is a 0-dim scalar");
    }
    assert_eq!(dtype_of("net.accum_train_in_hours").dtype, StoredDtype::Candle(DType::F32));
}

#[test]
fn cosmos_policy_keymap_serves_the_dit_tree() {
    let raw = twin("cosmos/weights.safetensors");
    // expected: strip `net.`, drop the documented skips (string rules written out here)
    let want: BTreeMap<String, Tensor> = raw
        .iter()
        .filter_map(|(k, t)| {
            let k = k.strip_prefix("net.")?;
            let skip = k.ends_with("._extra_state") || k.starts_with("accum_") || k.starts_with("pos_embedder.");
            (!skip).then(|| (k.to_string(), t.clone()))
        })
        .collect();
    assert_eq!(want.len(), 111 - 17 - 4 - 3);

    for file in ["cosmos/checkpoint.pt", "cosmos/weights.safetensors"] {
        let ckpt = Checkpoint::open(golden(file)).unwrap().map(&KeyMap::cosmos_policy()).unwrap();
        assert_same(&ckpt, &want);
        let reasons: BTreeMap<&str, usize> = ckpt.skipped().iter().fold(BTreeMap::new(), |mut m, s| {
            *m.entry(s.reason.as_str()).or_default() += 1;
            m
        });
        assert_eq!(
            reasons,
            BTreeMap::from([
                ("TransformerEngine extra state (`*._extra_state`)", 17),
                ("training counter (`accum_*`)", 4),
                ("RoPE buffer, recomputed (spec §7) (`pos_embedder.*`)", 3),
            ]),
            "{file}"
        );
        assert!(ckpt.aliases().is_empty());
    }
}

#[test]
fn fastwam_nested_payload_is_flattened() {
    let want = twin("fastwam/weights.safetensors");
    let ckpt = Checkpoint::open(golden("fastwam/checkpoint.pt")).unwrap().map(&KeyMap::fastwam()).unwrap();
    assert_eq!(ckpt.len(), 247);
    assert!(ckpt.keys().any(|k| k.starts_with("mot.mixtures.video.blocks.0.")));
    assert!(ckpt.keys().any(|k| k.starts_with("mot.mixtures.action.blocks.0.")));
    assert!(ckpt.info("proprio_encoder.weight").is_some());
    assert_same(&ckpt, &want);
    let skipped: BTreeMap<&str, &str> = ckpt.skipped().iter().map(|s| (s.key.as_str(), s.reason.as_str())).collect();
    assert_eq!(
        skipped,
        BTreeMap::from([
            ("step", "not a tensor (int 12345)"),
            ("torch_dtype", "not a tensor (str \"torch.bfloat16\")"),
        ])
    );
}

#[test]
fn motus_deepspeed_module_with_aliases_collapsed() {
    let want = twin("motus/weights.safetensors");
    let raw = Checkpoint::open(golden("motus/mp_rank_00_model_states.pt")).unwrap();
    assert_eq!(raw.len(), 807, "module entries including aliases");
    assert!(raw.keys().all(|k| k.starts_with("module.")));

    let ckpt = raw.map(&KeyMap::motus()).unwrap();
    assert_eq!(ckpt.len(), 301);
    assert_same(&ckpt, &want);
    assert_eq!(ckpt.aliases().len(), 807 - 301);
    let per_prefix: BTreeMap<String, usize> = ckpt.aliases().iter().fold(BTreeMap::new(), |mut m, a| {
        let prefix: Vec<&str> = a.alias.split('.').take(3).collect();
        *m.entry(prefix.join(".")).or_default() += 1;
        m
    });
    assert_eq!(
        per_prefix,
        BTreeMap::from([
            ("module.action_module.action_expert".to_string(), 59),
            ("module.action_module.video_model".to_string(), 123),
            ("module.action_module.vlm_model".to_string(), 81),
            ("module.und_module.und_expert".to_string(), 38),
            ("module.und_module.vlm_model".to_string(), 81),
            ("module.video_module.video_model".to_string(), 123),
            ("module.vlm_model.lm_head".to_string(), 1),
        ])
    );
    assert!(ckpt.aliases().iter().any(|a| a.alias == "module.vlm_model.lm_head.weight"
        && a.canonical == "vlm_model.model.language_model.embed_tokens.weight"));
    let skipped: BTreeSet<&str> = ckpt.skipped().iter().map(|s| s.key.as_str()).collect();
    assert_eq!(skipped, BTreeSet::from(["dp_world_size", "global_steps"]));
}

#[test]
fn motus_safetensors_twin_needs_no_aliasing() {
    // the twin already holds the canonical names: the Motus map (which selects `module`) does
    // not apply, the identity does
    let err = Checkpoint::open(golden("motus/weights.safetensors")).unwrap().map(&KeyMap::motus()).unwrap_err();
    assert!(err.to_string().contains("no entries under `module.`"), "{err}");
}

#[test]
fn wan_vae_and_umt5_flat_state_dicts() {
    for (pt, st) in [
        ("vae21/checkpoint.pth", "vae21/weights.safetensors"),
        ("vae22/checkpoint.pth", "vae22/weights.safetensors"),
        ("umt5/wan_checkpoint.pth", "umt5/wan_weights.safetensors"),
    ] {
        let ckpt = Checkpoint::open(golden(pt)).unwrap();
        assert!(ckpt.skipped().is_empty(), "{pt}: {:?}", ckpt.skipped());
        assert_same(&ckpt, &twin(st));
    }
}

#[test]
fn loads_cast_to_bf16_through_a_strict_var_builder() {
    let ckpt = Checkpoint::open(golden("umt5/wan_checkpoint.pth")).unwrap();
    let want = twin("umt5/wan_weights.safetensors");
    let strict = wamachine_core::checkpoint::StrictBackend::new(&ckpt);
    let vb = strict.var_builder(DType::BF16, &Device::Cpu);
    for (key, t) in &want {
        let got = vb.get(t.dims(), key).unwrap();
        assert_eq!(got.dtype(), DType::BF16);
        let expected = t.to_dtype(DType::BF16).unwrap().to_dtype(DType::F32).unwrap();
        assert_eq!(bits(&got.to_dtype(DType::F32).unwrap()), bits(&expected), "{key}");
    }
    strict.finish().unwrap();
}

/// The fuzz seeds were written by Python's own pickler (protocols 2, 4, 5) with the globals
/// `torch.save` emits: OrderedDict state dicts, `_rebuild_parameter`, `_rebuild_from_type_v2`,
/// memoized aliases. Every storage record holds the bytes 0..64.
#[test]
fn python_pickler_files_of_protocols_2_4_5() {
    let seed = |name: &str| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/seeds/torch_zip").join(name);
    let bytes = |range: std::ops::Range<u8>| range.collect::<Vec<u8>>();
    for name in ["seed0.pt", "seed2.pt"] {
        let ckpt = Checkpoint::open(seed(name)).unwrap().map(&KeyMap::cosmos_policy()).unwrap();
        assert_eq!(ckpt.keys().collect::<Vec<_>>(), vec!["blocks.0.b", "blocks.0.w", "h", "p", "s"], "{name}");
        assert_eq!(ckpt.raw_bytes("blocks.0.w").unwrap(), bytes(0..32), "{name}");
        assert_eq!(ckpt.raw_bytes("blocks.0.b").unwrap(), bytes(32..64), "{name}: offset 8 floats");
        assert_eq!(ckpt.info("h").unwrap().dtype, StoredDtype::Candle(DType::BF16));
        assert_eq!(ckpt.raw_bytes("h").unwrap(), bytes(8..32), "{name}: bf16 [2, 2, 3] at offset 4");
        assert_eq!(ckpt.raw_bytes("p").unwrap(), bytes(8..20), "{name}: parameter");
        assert_eq!(ckpt.raw_bytes("s").unwrap(), bytes(4..12), "{name}: tensor subclass");
        assert_eq!(ckpt.skipped().len(), 2, "{name}: counter and extra state");
    }
    for name in ["seed1.pt", "seed3.pt"] {
        let ckpt = Checkpoint::open(seed(name)).unwrap().map(&KeyMap::motus()).unwrap();
        let embed = "vlm_model.model.language_model.embed_tokens.weight";
        assert_eq!(ckpt.keys().collect::<Vec<_>>(), vec!["video_model.x", embed, "y"], "{name}");
        assert_eq!(ckpt.aliases().len(), 2, "{name}");
        assert!(matches!(
            ckpt.get("y", &Device::Cpu),
            Err(wamachine_core::checkpoint::CheckpointError::NonContiguous { .. })
        ));
        let mut skipped: Vec<&str> = ckpt.skipped().iter().map(|s| s.key.as_str()).collect();
        skipped.sort_unstable();
        assert_eq!(skipped, vec!["7", "f", "l", "n", "size", "step", "torch_dtype"], "{name}");
    }
}
