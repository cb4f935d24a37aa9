//! Shared by the CLI tests: runs the built `wamachine` binary.
//!
//! Every `tests/cli_*.rs` compiles its own copy of this module (`mod common;`), so an item
//! that only some of them use carries `#[allow(dead_code)]`, saying who uses it.

use std::collections::BTreeSet;
use std::process::Command;

/// What one `wamachine` invocation produced.
pub struct Run {
    /// The exit code; `None` if a signal ended the process.
    pub code: Option<i32>,
    pub stdout: String,
    pub stderr: String,
}

impl Run {
    /// Exit status 0.
    #[allow(dead_code)] // cli_errors checks `code` itself
    pub fn ok(&self) -> bool {
        self.code == Some(0)
    }

    /// stdout then stderr (for messages that may go to either).
    pub fn output(&self) -> String {
        format!("{}{}", self.stdout, self.stderr)
    }
}

/// Runs `wamachine` with these arguments and waits for it.
pub fn wamachine(args: &[&str]) -> Run {
    let out = Command::new(env!("CARGO_BIN_EXE_wamachine")).args(args).output().expect("run wamachine");
    Run {
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// The fields of every mode of the bench and eval JSON, exactly as CONVENTIONS "Names"
/// (`ModeReport` in crates/stateful).
#[allow(dead_code)] // cli_bench, cli_eval
pub const MODE_FIELDS: [&str; 14] = [
    "replans",
    "gpu_ms_per_replan",
    "gpu_ms_p50",
    "gpu_ms_p95",
    "o2a_ms",
    "o2a_ms_p50",
    "o2a_ms_p95",
    "r_rr",
    "skip_fraction",
    "r_or",
    "coverage",
    "layer_evals_per_replan",
    "action_rmse_vs_native",
    "success_rate",
];

/// The keys of a JSON object.
#[allow(dead_code)] // cli_bench, cli_eval
pub fn keys(v: &serde_json::Value) -> BTreeSet<String> {
    v.as_object().expect("an object").keys().cloned().collect()
}

/// A set of names, to compare with [`keys`].
#[allow(dead_code)] // cli_bench, cli_eval
pub fn set(names: &[&str]) -> BTreeSet<String> {
    names.iter().map(|s| s.to_string()).collect()
}
