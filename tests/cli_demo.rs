//! `wamachine demo` end to end: one model, a few replans.

mod common;

use common::wamachine;

#[test]
fn demo_prints_the_native_and_stateful_table() {
    let r = wamachine(&["demo", "--model", "cosmos", "--replans", "5"]);
    assert!(r.ok(), "{}", r.output());
    let (out, err) = (&r.stdout, &r.stderr);
    for column in [
        "replans",
        "DiT ms/replan",
        "O2A ms",
        "speedup DiT",
        "r_RR",
        "layer-skip",
        "r_OR",
        "coverage",
        "action RMSE vs native",
    ] {
        assert!(out.contains(column), "column {column} missing:\n{out}");
    }
    let row = |mode: &str| {
        out.lines().find(|l| l.starts_with(&format!("{mode} "))).unwrap_or_else(|| panic!("no {mode} row:\n{out}"))
    };
    let native: Vec<&str> = row("native").split_whitespace().collect();
    let stateful: Vec<&str> = row("stateful").split_whitespace().collect();
    assert_eq!(native[1], "5", "{out}");
    assert_eq!(stateful[1], "5", "{out}");
    assert_eq!(native[4], "1.00x", "native is its own baseline: {out}");
    // stateful: an RMSE number, RR and OR statistics
    assert!(stateful.last().unwrap().contains('e'), "{out}");
    assert!(stateful.iter().filter(|c| c.ends_with('%')).count() == 4, "{out}");
    assert!(out.contains("Cosmos Policy (cosmos, tiny: D96-L8 trained"), "the trained tiny model: {out}");
    assert!(out.contains("observations: the reacher's rendered frames (primary, wrist 32×32)"), "the road: {out}");
    assert!(out.contains("done in"), "{out}");
    assert!(err.is_empty(), "no progress bar or warnings off a terminal: {err}");
}
