//! The verify rows against the official-code golden vectors (CONVENTIONS.md tolerances).

mod common;

use wamachine_core::golden::{Report, Status, Tolerances};

#[test]
fn verify_passes_every_supported_row() {
    let golden = common::golden();
    let mut report = Report::new(&golden, Tolerances::default());
    wamachine_motus::verify(&golden, &mut report).unwrap();
    println!("{report}");
    assert_eq!(report.count(Status::Failed), 0, "failed rows:\n{report}");

    // worst L2-relative error per row group (name up to the first index)
    for (group, (name, e)) in report.worst_by_group() {
        println!("worst {group:<24} {e:.3e} ({name})");
    }

    // every row is computed (the VLM stage by wamachine-qwen3vl) or a recorded input
    assert_eq!(report.count(Status::NotSupported), 0, "{report}");
    assert_eq!(report.count(Status::Input), 13);
    assert_eq!(report.count(Status::Passed), 112);
    for must in [
        "vlm.last_hidden",
        "vlm.position_ids",
        "vlm.deepstack.1",
        "und.h.0",
        "video.h.4",
        "action.h.4",
        "und.h.4",
        "out.video_velocity",
        "infer.actions",
        "dbg.l0.joint_q",
    ] {
        assert_eq!(report.rows().find(|(n, _)| *n == must).unwrap().1.status, Status::Passed, "{must}");
    }
}
