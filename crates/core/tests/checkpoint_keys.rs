//! The ready-made key maps against the spec key lists (docs/specs/*.tsv, full size): the names
//! the model sees are exactly the spec's keys minus the documented skips, and the golden
//! checkpoints (small configs of the same architectures) use only those names.

use std::collections::BTreeSet;
use std::path::PathBuf;

use wamachine_core::checkpoint::{Checkpoint, KeyMap};

fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(rel)
}

/// Rows of a spec TSV (comment and header lines removed), split into columns.
fn tsv(rel: &str) -> Vec<Vec<String>> {
    std::fs::read_to_string(repo(rel))
        .unwrap()
        .lines()
        .filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with("key\t"))
        .map(|l| l.split('\t').map(str::to_string).collect())
        .collect()
}

fn mapped<'a>(map: &KeyMap, keys: impl IntoIterator<Item = &'a str>) -> BTreeSet<String> {
    keys.into_iter().filter_map(|k| map.map_key(k)).collect()
}

fn golden_keys(rel: &str, map: &KeyMap) -> BTreeSet<String> {
    let ckpt = Checkpoint::open(repo(rel)).unwrap().map(map).unwrap();
    ckpt.keys().map(str::to_string).collect()
}

#[test]
fn cosmos_policy_serves_exactly_the_parameters() {
    let rows = tsv("docs/specs/cosmos-policy-keys.tsv");
    assert_eq!(rows.len(), 687);
    // kind column: param / buffer / te_extra_state(ignore); the model loads the params
    let params: BTreeSet<String> =
        rows.iter().filter(|r| r[3] == "param").map(|r| r[0].strip_prefix("net.").unwrap().to_string()).collect();
    assert_eq!(params.len(), 567);
    let map = KeyMap::cosmos_policy();
    assert_eq!(mapped(&map, rows.iter().map(|r| r[0].as_str())), params);
    assert!(golden_keys("tests/golden/cosmos/checkpoint.pt", &map).is_subset(&params));
}

#[test]
fn fastwam_serves_the_spec_names_unchanged() {
    let keys: BTreeSet<String> = tsv("docs/specs/fast-wam-idm.keys.tsv").into_iter().map(|r| r[0].clone()).collect();
    assert_eq!(keys.len(), 1651);
    let map = KeyMap::fastwam();
    assert_eq!(mapped(&map, keys.iter().map(String::as_str)), keys);
    let golden = golden_keys("tests/golden/fastwam/checkpoint.pt", &map);
    assert!(golden.is_subset(&keys), "{:?}", golden.difference(&keys).collect::<Vec<_>>());
}

#[test]
fn motus_collapses_the_official_state_dict_onto_the_1989_canonical_keys() {
    let canonical: BTreeSet<String> = tsv("docs/specs/motus.keys.tsv").into_iter().map(|r| r[0].clone()).collect();
    assert_eq!(canonical.len(), 1989);
    // the official state dict: `module.` + canonical keys + every alias (spec motus §8)
    let mut official: Vec<String> = canonical.iter().map(|k| format!("module.{k}")).collect();
    for k in &canonical {
        for (canon, aliases) in [
            ("video_model.", &["video_module.video_model.", "action_module.video_model."][..]),
            ("vlm_model.", &["und_module.vlm_model.", "action_module.vlm_model."][..]),
            ("und_expert.", &["und_module.und_expert."][..]),
            ("action_expert.", &["action_module.action_expert."][..]),
        ] {
            if let Some(rest) = k.strip_prefix(canon) {
                official.extend(aliases.iter().map(|a| format!("module.{a}{rest}")));
            }
        }
    }
    // the tied lm_head, under the canonical and both alias prefixes of the full VLM
    for vlm in ["vlm_model.", "und_module.vlm_model.", "action_module.vlm_model."] {
        official.push(format!("module.{vlm}lm_head.weight"));
    }
    assert_eq!(official.len(), 5431, "spec: 5,431 entries for 1,989 distinct tensors");
    let map = KeyMap::motus();
    assert_eq!(mapped(&map, official.iter().map(String::as_str)), canonical);
    let golden = golden_keys("tests/golden/motus/mp_rank_00_model_states.pt", &map);
    assert!(golden.is_subset(&canonical), "{:?}", golden.difference(&canonical).collect::<Vec<_>>());
}

#[test]
fn wan_vae_golden_keys_are_the_spec_keys() {
    for (tsv_file, pt) in [
        ("docs/specs/wan-vae21.keys.tsv", "tests/golden/vae21/checkpoint.pth"),
        ("docs/specs/wan-vae22.keys.tsv", "tests/golden/vae22/checkpoint.pth"),
    ] {
        let keys: BTreeSet<String> = tsv(tsv_file).into_iter().map(|r| r[0].clone()).collect();
        assert_eq!(golden_keys(pt, &KeyMap::new()), keys, "{pt}");
    }
}
