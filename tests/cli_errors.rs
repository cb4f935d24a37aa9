//! Bad invocations: one line on stderr naming what, where and what to do; non-zero exit.

mod common;

use common::wamachine;

fn one_line_error(args: &[&str]) -> String {
    let r = wamachine(args);
    let err = &r.stderr;
    assert!(r.code.is_some_and(|c| c != 0), "{args:?} must fail: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
    assert!(err.starts_with("error: "), "{err}");
    err.trim_end().to_string()
}

#[test]
fn malformed_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("broken.safetensors");
    std::fs::write(
        &path,
        b"\x40\x00\x00\x00\x00\x00\x00\x00{\"a\": {\"dtype\": \"F32\", \"shape\": [2], \"data_offsets\": [0, 8]",
    )
    .unwrap();
    let err = one_line_error(&["inspect", "--checkpoint", path.to_str().unwrap()]);
    assert!(err.contains(path.to_str().unwrap()) && err.contains("corrupt or truncated"), "{err}");
    let text = dir.path().join("notes.txt");
    std::fs::write(&text, "hello").unwrap();
    let err = one_line_error(&["inspect", "--checkpoint", text.to_str().unwrap()]);
    assert!(err.contains("not a checkpoint"), "{err}");
    let err = one_line_error(&["bench", "--model", "cosmos", "--checkpoint", path.to_str().unwrap()]);
    assert!(err.contains("loading cosmos from") && err.contains("corrupt or truncated"), "{err}");
}

#[test]
fn wrong_model_name() {
    let err = one_line_error(&["bench", "--model", "gpt"]);
    assert!(
        err.contains("invalid value 'gpt' for '--model <MODEL>'") && err.contains("cosmos, fastwam, motus"),
        "{err}"
    );
    assert!(err.contains("--help"), "{err}");
    let err = one_line_error(&["demo", "--model", "cosmo"]);
    assert!(err.contains("similar value exists: 'cosmos'"), "{err}");
}

#[test]
fn bad_profile_value() {
    let err = one_line_error(&["bench", "--model", "cosmos", "--replans", "1", "--set", "rr.gamma_cos=1.5"]);
    assert!(
        err.contains("profile overrides `rr.gamma_cos=1.5`: profile.rr.gamma_cos: must be in [-1, 1], got 1.5"),
        "{err}"
    );
    let err = one_line_error(&["bench", "--model", "cosmos", "--replans", "1", "--set", "rr.gama_cos=0.9"]);
    assert!(err.contains("unknown key `gama_cos`"), "{err}");
    let err = one_line_error(&["bench", "--model", "cosmos", "--set", "or.force=sometimes"]);
    assert!(err.contains("profile.or.force"), "{err}");
}

#[test]
fn bad_device_and_numbers() {
    let err = one_line_error(&["bench", "--model", "cosmos", "--device", "tpu"]);
    assert!(err.contains("unknown device `tpu`"), "{err}");
    let err = one_line_error(&["bench", "--model", "cosmos", "--replans", "0"]);
    assert!(err.contains("--replans"), "{err}");
    let err = one_line_error(&["bench", "--model", "cosmos", "--replans", "many"]);
    assert!(err.contains("invalid value 'many'"), "{err}");
}

#[test]
fn help_is_complete() {
    let r = wamachine(&["--help"]);
    assert_eq!(r.code, Some(0), "{}", r.output());
    let out = &r.stdout;
    for cmd in ["demo", "bench", "inspect", "verify"] {
        assert!(out.lines().any(|l| l.trim_start().starts_with(cmd)), "{cmd} in --help:\n{out}");
    }
    let r = wamachine(&["bench", "--help"]);
    assert_eq!(r.code, Some(0), "{}", r.output());
    let out = &r.stdout;
    for flag in [
        "--model",
        "--size",
        "--mode",
        "--replans",
        "--device",
        "--dtype",
        "--checkpoint",
        "--json",
        "--plot",
        "--set",
        "--config",
    ] {
        assert!(out.contains(flag), "{flag} in bench --help:\n{out}");
    }
    let out = wamachine(&["inspect", "--help"]).stdout;
    assert!(out.contains("--checkpoint"), "{out}");
}

#[test]
fn bad_serve_and_act_invocations() {
    let err = one_line_error(&["serve"]);
    assert!(err.contains("--model") && err.contains("required"), "{err}");
    let err = one_line_error(&["serve", "--model", "cosmos", "--model-dir", "models/tiny"]);
    assert!(err.contains("cannot be used with"), "{err}");
    let empty = std::env::temp_dir().join(format!("wamachine-no-profile-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let err = one_line_error(&["serve", "--model-dir", empty.to_str().unwrap()]);
    assert!(err.contains("no profile in the folder") && err.contains("fastwam.toml"), "{err}");
    std::fs::remove_dir_all(&empty).unwrap();
    let err = one_line_error(&["serve", "--model", "cosmos", "--episode-jump=-1"]);
    assert!(err.contains("--episode-jump must be a factor ≥ 0"), "{err}");
    let err = one_line_error(&["act", "--connect", "ws://127.0.0.1:9", "--malformed", "1.5"]);
    assert!(err.contains("--malformed is a probability in [0, 1], got 1.5"), "{err}");
    // nothing listens on port 9: the client names the server and exits non-zero
    let r = wamachine(&["act", "--connect", "ws://127.0.0.1:9", "--requests", "1"]);
    assert_eq!(r.code, Some(1), "{}", r.stderr);
    assert!(r.stderr.contains("client 0: connection: ws://127.0.0.1:9"), "{}", r.stderr);
}
