//! Strict loading of the official DeepSpeed file and of the canonical safetensors; errors that
//! name every missing, mis-shaped and unexpected key (denoiser and VLM part alike).

mod common;

use std::collections::{BTreeSet, HashMap};

use candle_core::{DType, Device, Tensor};
use common::{assert_bitwise, golden_call, golden_config, golden_model, GOLDEN};
use wamachine_core::checkpoint::{Checkpoint, KeyMap};
use wamachine_core::SplitDit;
use wamachine_motus::{key_map, load, VlmKeys, VLM_SKIP};

#[test]
fn deepspeed_file_collapses_aliases_and_matches_the_safetensors() {
    let pt = Checkpoint::open(format!("{GOLDEN}/mp_rank_00_model_states.pt")).unwrap();
    let keymap = key_map(pt.format());
    let pt = pt.map(&keymap).unwrap();
    assert_eq!(pt.len(), 301); // 807 entries of `module`, 301 distinct tensors
    assert_eq!(pt.aliases().len(), 807 - 301);
    // the non-tensor entries (`dp_world_size`, `global_steps`) and nothing else are skipped
    let skipped: BTreeSet<&str> = pt.skipped().iter().map(|s| s.key.as_str()).collect();
    assert_eq!(skipped, BTreeSet::from(["dp_world_size", "global_steps"]));

    let from_pt = golden_model(DType::F32);
    let from_st = load(&golden_config(), format!("{GOLDEN}/weights.safetensors"), DType::F32, &Device::Cpu).unwrap();
    let (cond, input) = golden_call(&from_pt);
    let (cond_st, _) = golden_call(&from_st);
    let a = from_pt.forward(&input, &cond).unwrap();
    let b = from_st.forward(&input, &cond_st).unwrap();
    assert_bitwise(&a.video, &b.video, "video velocity");
    assert_bitwise(&a.action_tokens, &b.action_tokens, "action tokens");
}

#[test]
fn vlm_keys_are_skipped_by_name_and_accounted_for_one_by_one() {
    let path = format!("{GOLDEN}/mp_rank_00_model_states.pt");
    let raw = Checkpoint::open(&path).unwrap();
    let dit = raw.map(&KeyMap::motus().skip(VLM_SKIP.0, VLM_SKIP.1)).unwrap();
    // every skipped tensor entry is a VLM entry (canonical or alias), skipped by the named rule
    let vlm_rule: Vec<&str> =
        dit.skipped().iter().filter(|s| s.reason.contains(VLM_SKIP.1)).map(|s| s.key.as_str()).collect();
    let canonical: BTreeSet<String> = vlm_rule.iter().map(|k| KeyMap::motus().map_key(k).unwrap()).collect();
    let expected: BTreeSet<String> = golden_config().vlm.keys().into_keys().collect();
    assert_eq!(canonical, expected);
    assert_eq!(vlm_rule.len(), 3 * expected.len() + 1); // three prefixes + the tied lm_head
    assert!(dit.keys().all(|k| !k.starts_with("vlm_model.")));
}

/// The golden weights with `edit` applied, saved as safetensors in a temp dir.
fn edited_checkpoint(edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> (tempfile::TempDir, std::path::PathBuf) {
    let mut tensors = candle_core::safetensors::load(format!("{GOLDEN}/weights.safetensors"), &Device::Cpu).unwrap();
    edit(&mut tensors);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    (dir, path)
}

#[test]
fn strict_errors_name_every_bad_key() {
    let dropped = "action_expert.blocks.1.wan_action_o.weight";
    let reshaped = "video_model.wan_model.blocks.2.ffn.0.bias";
    let vlm_dropped = "vlm_model.model.visual.blocks.0.norm1.bias";
    let vlm_reshaped = "vlm_model.model.language_model.norm.weight";
    let extra = "und_expert.blocks.0.extra.weight";
    let (_dir, path) = edited_checkpoint(|t| {
        t.remove(dropped).unwrap();
        t.remove(vlm_dropped).unwrap();
        let b = t[reshaped].clone();
        t.insert(reshaped.into(), b.reshape((2, 64)).unwrap());
        let n = t[vlm_reshaped].clone();
        t.insert(vlm_reshaped.into(), n.reshape((6, 8)).unwrap());
        t.insert(extra.into(), Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap());
    });
    let err = load(&golden_config(), &path, DType::F32, &Device::Cpu).unwrap_err().to_string();
    for needle in [
        format!("1 missing key: `{dropped}`"),
        format!("1 missing key: `{vlm_dropped}`"),
        format!("shape mismatch for `{reshaped}`: expected [128], found [2, 64]"),
        format!("shape mismatch for `{vlm_reshaped}`: expected [48], found [6, 8]"),
        format!("1 unexpected key: `{extra}`"),
    ] {
        assert!(err.contains(&needle), "`{needle}` not in: {err}");
    }

    // only a denoiser key missing: the VLM part passes, the error names just that key
    let (_dir, path) = edited_checkpoint(|t| {
        t.remove(dropped).unwrap();
    });
    let err = load(&golden_config(), &path, DType::F32, &Device::Cpu).unwrap_err().to_string();
    assert!(err.ends_with(&format!("1 missing key: `{dropped}`")), "{err}");
}
