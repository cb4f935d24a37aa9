//! Every row of tests/golden/qwen3vl against the Hugging Face run (CONVENTIONS.md tolerances).

use wamachine_core::golden::{Golden, Report, Status, Tolerances};

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/qwen3vl");

#[test]
fn verify_passes_every_row() {
    let golden = Golden::open(GOLDEN).unwrap();
    let mut report = Report::new(&golden, Tolerances::default());
    wamachine_qwen3vl::verify(&golden, &mut report).unwrap();
    println!("{report}");

    // worst L2-relative error per row group (name up to the first index)
    for (group, (name, e)) in report.worst_by_group() {
        println!("worst {group:<24} {e:.3e} ({name})");
    }
    assert_eq!(report.count(Status::Failed), 0, "failed rows:\n{report}");
    assert_eq!(report.count(Status::NotSupported), 0, "{report}");
    assert_eq!(report.count(Status::Input), 3);
    assert_eq!(report.count(Status::Passed), golden.names().len() - 3);
}
