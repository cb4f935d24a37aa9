//! `wamachine verify` end to end on the golden folders copied into tests/golden.

use std::process::Command;

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/golden/");

fn wamachine(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_wamachine")).args(args).output().expect("run wamachine");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr))
}

#[test]
fn verify_lists_every_golden_tensor_and_nothing_fails() {
    for model in ["cosmos", "fastwam", "motus"] {
        let dir = format!("{GOLDEN}{model}");
        let (ok, out) = wamachine(&["verify", "--model", model, "--golden", &dir]);
        assert!(ok, "{model}: {out}");
        assert!(!out.contains("FAILED"), "{model}: {out}");
        let golden = wamachine::core::golden::Golden::open(&dir).unwrap();
        for name in golden.names() {
            assert!(out.lines().any(|l| l.starts_with(&format!("{name} "))), "{model}: row {name} missing");
        }
    }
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
