//! The verify rows against tests/golden/fastwam at the CONVENTIONS.md tolerances.

mod common;

use common::GOLDEN;
use wamachine_core::golden::{Golden, Report, Status, Tolerances};

/// Golden tensors that are inputs of the recorded computations, not results.
const INPUTS: [&str; 8] = [
    "in.context_mask",
    "in.context_text",
    "in.context_text_mask",
    "in.first_frame_latent",
    "in.proprio",
    "infer.noise_action",
    "infer.noise_seed",
    "infer.noise_video",
];

#[test]
fn every_computed_row_passes() {
    let golden = Golden::open(GOLDEN).unwrap();
    let mut report = Report::new(&golden, Tolerances::default());
    wamachine_fastwam::verify(&golden, &mut report).unwrap();
    println!("{report}");
    for (group, (name, e)) in report.worst_by_group() {
        println!("worst {group:<24} {e:.3e} ({name})");
    }
    let failed: Vec<_> = report
        .rows()
        .filter(|(_, r)| r.status == Status::Failed)
        .map(|(n, r)| format!("{n} {:?} {:?}", r.rel_l2, r.note))
        .collect();
    assert!(failed.is_empty(), "failed rows: {failed:#?}");
    assert_eq!(report.count(Status::NotSupported), 0, "{report}");
    let inputs: Vec<_> = report.rows().filter(|(_, r)| r.status == Status::Input).map(|(n, _)| n).collect();
    assert_eq!(inputs, INPUTS);
    assert_eq!(report.count(Status::Passed), golden.names().len() - INPUTS.len());
}
