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
    let mut groups: std::collections::BTreeMap<String, (f64, String)> = Default::default();
    for (name, row) in report.rows() {
        if let Some(e) = row.rel_l2 {
            let group = name.split('.').take(2).collect::<Vec<_>>().join(".");
            let slot = groups.entry(group).or_insert((0.0, String::new()));
            if e >= slot.0 {
                *slot = (e, name.to_string());
            }
        }
    }
    for (group, (e, name)) in &groups {
        println!("worst {group:<16} {e:.3e} ({name})");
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
