//! `wamachine verify` end to end on the golden folders copied into tests/golden.

use std::process::Command;

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/");

fn wamachine(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_wamachine")).args(args).output().expect("run wamachine");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr))
}

#[test]
fn verify_lists_every_golden_tensor_and_nothing_fails() {
    for model in ["cosmos", "fastwam", "motus", "vae21", "vae22", "umt5", "qwen3vl"] {
        let dir = format!("{GOLDEN}{model}");
        let (ok, out) = wamachine(&["verify", "--model", model, "--golden", &dir]);
        assert!(ok, "{model}: {out}");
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
        let (ok, out) = wamachine(&["verify", "--model", model, "--golden", &format!("{GOLDEN}{model}"), "--strict"]);
        assert!(ok, "{model}: {out}");
        assert!(out.contains(" 0 not yet supported"), "{model}: {out}");
    }
}

#[test]
fn a_tighter_tolerance_fails_rows() {
    let (ok, out) =
        wamachine(&["verify", "--model", "cosmos", "--golden", &format!("{GOLDEN}cosmos"), "--tol", "1e-9"]);
    assert!(!ok, "{out}");
    assert!(out.contains("FAILED"), "{out}");
}

#[test]
fn bad_invocations_give_one_line_errors() {
    let (ok, out) = wamachine(&["verify", "--model", "cosmos", "--golden", "/nonexistent/golden"]);
    assert!(!ok);
    assert_eq!(out.trim().lines().count(), 1, "{out}");
    assert!(out.starts_with("error:") && out.contains("/nonexistent/golden"), "{out}");
    let (ok, out) = wamachine(&["verify", "--model", "gpt", "--golden", GOLDEN]);
    assert!(!ok);
    assert!(out.contains("invalid value 'gpt'"), "{out}");
}
