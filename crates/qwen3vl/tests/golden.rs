//! Every row of tests/golden/qwen3vl against the Hugging Face run (CONVENTIONS.md tolerances).

use std::collections::BTreeMap;

use wamachine_core::golden::{Golden, Report, Status, Tolerances};

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/qwen3vl");

#[test]
fn verify_passes_every_row() {
    let golden = Golden::open(GOLDEN).unwrap();
    let mut report = Report::new(&golden, Tolerances::default());
    wamachine_qwen3vl::verify(&golden, &mut report).unwrap();
    println!("{report}");

    // worst L2-relative error per row group (name up to the first index)
    let mut worst: BTreeMap<String, (f64, String)> = BTreeMap::new();
    for (name, row) in report.rows() {
        if let Some(e) = row.rel_l2 {
            let group = name.split('.').take_while(|p| p.parse::<usize>().is_err()).collect::<Vec<_>>().join(".");
            let slot = worst.entry(group).or_insert((0.0, String::new()));
            if e >= slot.0 {
                *slot = (e, name.to_string());
            }
        }
    }
    for (group, (e, name)) in &worst {
        println!("worst {group:<24} {e:.3e} ({name})");
    }
    assert_eq!(report.count(Status::Failed), 0, "failed rows:\n{report}");
    assert_eq!(report.count(Status::NotSupported), 0, "{report}");
    assert_eq!(report.count(Status::Input), 3);
    assert_eq!(report.count(Status::Passed), golden.names().len() - 3);
}
