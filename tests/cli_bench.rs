//! `wamachine bench` end to end: the ablation JSON (exact CONVENTIONS field set) and the SVG.

mod common;

use common::{keys, set, wamachine, MODE_FIELDS};

#[test]
fn ablation_writes_the_conventions_json_and_the_plot() {
    let dir = tempfile::tempdir().unwrap();
    let json_path = dir.path().join("out.json");
    let svg_path = dir.path().join("out.svg");
    let r = wamachine(&[
        "bench",
        "--model",
        "fastwam",
        "--size",
        "tiny",
        "--mode",
        "ablation",
        "--replans",
        "6",
        "--json",
        json_path.to_str().unwrap(),
        "--plot",
        svg_path.to_str().unwrap(),
    ]);
    let out = r.output();
    assert!(r.ok(), "{out}");
    assert!(
        out.contains("observations: synthetic camera frames and states (primary 72×72, wrist 72×72; state 8)"),
        "{out}"
    );
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json_path).unwrap()).unwrap();
    assert_eq!(keys(&j), set(&["model", "size", "device", "dtype", "card", "modes"]));
    assert_eq!(
        (j["model"].as_str(), j["size"].as_str(), j["device"].as_str(), j["dtype"].as_str()),
        (Some("fastwam"), Some("tiny"), Some("cpu"), Some("f32"))
    );
    assert!(j["card"].as_str().is_some_and(|c| !c.is_empty()));
    let modes = &j["modes"];
    assert_eq!(keys(modes), set(&["native", "stateful", "no_tr", "no_or", "no_rr"]));
    for (name, m) in modes.as_object().unwrap() {
        assert_eq!(keys(m), set(&MODE_FIELDS), "{name}");
        assert_eq!(m["replans"], 6, "{name}");
        assert!(m["gpu_ms_per_replan"].as_f64().unwrap() > 0.0, "{name}");
        assert!(m["o2a_ms"].as_f64().unwrap() > 0.0, "{name}");
    }
    // native: no gates, no prefixes; stateful: both, and compared against native
    assert!(modes["native"]["r_or"].is_null() && modes["native"]["r_rr"].is_null());
    assert!(modes["stateful"]["r_or"].as_f64().is_some() && modes["stateful"]["r_rr"].as_f64().is_some());
    assert!(modes["stateful"]["action_rmse_vs_native"].as_f64().is_some_and(f64::is_finite));
    assert!(modes["no_or"]["r_or"].is_null(), "OR off: no prefixes");
    assert!(modes["no_rr"]["r_rr"].is_null(), "RR off: no gate attempts");
    let native_evals = modes["native"]["layer_evals_per_replan"].as_f64().unwrap();
    assert!(modes["stateful"]["layer_evals_per_replan"].as_f64().unwrap() < native_evals);

    let svg = std::fs::read_to_string(&svg_path).unwrap();
    assert!(svg.starts_with("<svg") || svg.starts_with("<?xml"), "{}", &svg[..100.min(svg.len())]);
    for label in ["stateful DiT", "native DiT", "no_tr DiT", "acceptance timeline", "RR acceptance"] {
        assert!(svg.contains(label), "plot lacks `{label}`");
    }
    for row in ["native", "stateful", "no_tr", "no_or", "no_rr"] {
        assert!(out.lines().any(|l| l.starts_with(&format!("{row} "))), "table row {row}:\n{out}");
        // The per-branch DiT time of every mode; the cost-weighted check of every mode but native.
        let line = |what: &str| out.lines().find(|l| l.starts_with(&format!("  {row:<8} {what}"))).map(str::to_string);
        let paths = line("paths: ").unwrap_or_else(|| panic!("paths line of {row}:\n{out}"));
        assert!(paths.contains("; DiT ms/replan by branch: steps "), "{paths}");
        assert!(paths.split("; prepare ").nth(1).is_some_and(|p| p.split(", ").count() == 2), "{paths}");
        let cost = line("GPU vs cost-weighted layer evals: ");
        assert_eq!(cost.is_some(), row != "native", "{row}:\n{out}");
        if let Some(cost) = cost {
            assert!(cost.contains("by branch, steps ×native: ms "), "{cost}");
        }
    }
}

#[test]
fn json_to_stdout_with_overrides() {
    let r = wamachine(&[
        "bench",
        "--model",
        "motus",
        "--replans",
        "3",
        "--set",
        "or.force=accept",
        "--set",
        "rr.force=rate:0.5",
        "--json",
        "-",
    ]);
    let out = r.output();
    assert!(r.ok(), "{out}");
    let start = out.find("{\n").expect("JSON on stdout");
    let end = out.rfind("\n}").expect("JSON end") + 2;
    let j: serde_json::Value = serde_json::from_str(&out[start..end]).unwrap();
    assert_eq!(keys(&j["modes"]), set(&["native", "stateful"]));
    assert_eq!(j["modes"]["stateful"]["r_or"], 1.0, "forced accept (κ_max = 1 for Motus skips every other prefix)");
    assert!(out.contains("overrides: or.force=accept, rr.force=rate:0.5"), "{out}");
}

#[test]
fn golden_checkpoint_with_its_config() {
    let root = env!("CARGO_MANIFEST_DIR");
    let r = wamachine(&[
        "bench",
        "--model",
        "cosmos",
        "--config",
        &format!("{root}/tests/golden/cosmos/config.json"),
        "--checkpoint",
        &format!("{root}/tests/golden/cosmos/checkpoint.pt"),
        "--replans",
        "3",
    ]);
    let out = r.output();
    assert!(r.ok(), "{out}");
    assert!(out.contains("size custom") && out.contains("checkpoint "), "{out}");
    assert!(out.contains("profile fitted to the model: branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }"), "{out}");
}
