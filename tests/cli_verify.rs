//! `wamachine verify` end to end on the golden folders copied into tests/golden.

mod common;

use common::wamachine;

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/");

#[test]
fn verify_lists_every_golden_tensor_and_nothing_fails() {
    for model in ["cosmos", "fastwam", "motus", "vae21", "vae22", "umt5", "qwen3vl"] {
        let dir = format!("{GOLDEN}{model}");
        let r = wamachine(&["verify", "--model", model, "--golden", &dir]);
        let out = r.output();
        assert!(r.ok(), "{model}: {out}");
        assert!(!out.contains("FAILED"), "{model}: {out}");
        // umT5 is verified on Wan's files (CONVENTIONS.md)
        let io = if model == "umt5" { "wan_io.safetensors" } else { "io.safetensors" };
        let golden = wamachine::core::golden::Golden::open_with(&dir, io).unwrap();
        for name in golden.names() {
            assert!(out.lines().any(|l| l.starts_with(&format!("{name} "))), "{model}: row {name} missing");
        }
    }
}

#[test]
fn strict_verify_passes_where_every_row_is_supported() {
    // Motus included: its `vlm.*` rows run the Rust Qwen3-VL (crates/qwen3vl).
    for model in ["cosmos", "fastwam", "motus", "vae21", "vae22", "umt5", "qwen3vl"] {
        let r = wamachine(&["verify", "--model", model, "--golden", &format!("{GOLDEN}{model}"), "--strict"]);
        let out = r.output();
        assert!(r.ok(), "{model}: {out}");
        assert!(out.contains(" 0 not yet supported"), "{model}: {out}");
    }
}

#[test]
fn a_tighter_tolerance_fails_rows() {
    let r = wamachine(&["verify", "--model", "cosmos", "--golden", &format!("{GOLDEN}cosmos"), "--tol", "1e-9"]);
    let out = r.output();
    assert!(!r.ok(), "{out}");
    assert!(out.contains("FAILED"), "{out}");
}

#[test]
fn bad_invocations_give_one_line_errors() {
    let r = wamachine(&["verify", "--model", "cosmos", "--golden", "/nonexistent/golden"]);
    let out = r.output();
    assert!(!r.ok());
    assert_eq!(out.trim().lines().count(), 1, "{out}");
    assert!(out.starts_with("error:") && out.contains("/nonexistent/golden"), "{out}");
    let r = wamachine(&["verify", "--model", "gpt", "--golden", GOLDEN]);
    let out = r.output();
    assert!(!r.ok());
    assert!(out.contains("invalid value 'gpt'"), "{out}");
}
