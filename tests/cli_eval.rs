//! `wamachine eval` end to end on the shipped tiny trained model (models/tiny), a few episodes.

mod common;

use common::{keys, set, wamachine, MODE_FIELDS};

#[test]
fn eval_reports_success_and_the_bench_shape_per_mode() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    let r =
        wamachine(&["eval", "--episodes", "2", "--mode", "stateful", "--baselines", "--json", json.to_str().unwrap()]);
    assert!(r.ok(), "{}", r.output());
    let out = &r.stdout;
    assert!(out.contains("native   success") && out.contains("stateful success"), "{out}");
    assert!(out.contains("baseline open-loop(cosmos)") && out.contains("baseline random"), "{out}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in ["model", "size", "device", "dtype", "card", "modes"] {
        assert!(v.get(key).is_some(), "key {key} missing: {v}");
    }
    assert_eq!(v["model"], "cosmos");
    assert_eq!(v["split"], "heldout");
    assert_eq!(v["episodes"], 2);
    let modes = v["modes"].as_object().unwrap();
    assert_eq!(modes.keys().map(String::as_str).collect::<Vec<_>>(), ["native", "stateful"]);
    for (key, m) in modes {
        // the bench shape: every CONVENTIONS field, nothing else
        assert_eq!(keys(m), set(&MODE_FIELDS), "{key}: {m}");
        let s = m["success_rate"].as_f64().unwrap_or_else(|| panic!("{key}: success_rate is a number: {m}"));
        assert!((0.0..=1.0).contains(&s) && (s * 2.0).fract() == 0.0, "{key}: {s} is k/2");
        // an episode is at least 2 and at most 15 replans (120 steps / 8-action chunks)
        let replans = m["replans"].as_u64().unwrap();
        assert!((4..=30).contains(&replans), "{key}: {replans} replans");
    }
    let native = &modes["native"];
    let stateful = &modes["stateful"];
    assert_eq!(native["layer_evals_per_replan"], 40.0, "native: 5 calls x 8 blocks");
    assert!(native["action_rmse_vs_native"].is_null());
    assert!(stateful["action_rmse_vs_native"].as_f64().unwrap().is_finite());
    assert!(
        stateful["layer_evals_per_replan"].as_f64().unwrap() < 40.0,
        "stateful evaluates fewer DiT layers per replan: {stateful}"
    );
    for b in ["open_loop", "random"] {
        assert!(v["baselines"][b]["success_rate"].as_f64().is_some(), "{v}");
    }
}

#[test]
fn eval_on_train_seeds_with_an_override_and_json_to_stdout() {
    let r = wamachine(&[
        "eval",
        "--episodes",
        "1",
        "--mode",
        "native",
        "--split",
        "train",
        "--first",
        "5000",
        "--json",
        "-",
    ]);
    assert!(r.ok(), "{}", r.output());
    let out = &r.stdout;
    let start = out.find("{\n").expect("JSON on stdout");
    let v: serde_json::Value = serde_json::from_str(&out[start..]).unwrap();
    assert_eq!(v["split"], "train");
    assert_eq!(v["first_episode"], 5000);
    assert_eq!(v["modes"].as_object().unwrap().len(), 1);
}

#[test]
fn bad_eval_invocations_give_one_line_errors() {
    let r = wamachine(&["eval", "--episodes", "0"]);
    let err = &r.stderr;
    assert!(!r.ok(), "{}", r.stdout);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("--episodes"), "{err}");
    let r = wamachine(&["eval", "--episodes", "1", "--model-dir", "/nonexistent/tiny"]);
    let err = &r.stderr;
    assert!(!r.ok());
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.starts_with("error:") && err.contains("/nonexistent/tiny"), "{err}");
    let r = wamachine(&["eval", "--episodes", "1", "--set", "rr.nonsense=3"]);
    let err = &r.stderr;
    assert!(!r.ok());
    assert!(err.contains("rr.nonsense"), "{err}");
    for model in ["fastwam", "motus"] {
        let r = wamachine(&["eval", "--episodes", "1", "--model", model]);
        assert!(!r.ok());
        assert!(r.stderr.contains(&format!("--model {model} needs --model-dir")), "{}", r.stderr);
        let r = wamachine(&["eval", "--episodes", "1", "--model", model, "--model-dir", "/nonexistent/folder"]);
        assert_eq!(r.stderr.trim().lines().count(), 1, "{}", r.stderr);
        assert!(r.stderr.contains("/nonexistent/folder/config.json"), "{}", r.stderr);
    }
}
