//! The bf16 speed path on the golden model: every computed row within a bf16 tolerance.

mod common;

use candle_core::{DType, Device};
use common::GOLDEN;
use wamachine_core::golden::{Golden, Report, Status, Tolerances};

#[test]
fn bf16_rows_stay_within_bf16_tolerance() {
    let golden = Golden::open(GOLDEN).unwrap();
    // single calls 2e-2, trajectories 2e-1 (CONVENTIONS.md scales both together)
    let mut report = Report::new(&golden, Tolerances { single: 2e-2 });
    wamachine_fastwam::verify::verify_on(&golden, &mut report, &Device::Cpu, DType::BF16).unwrap();
    let worst = |prefix: &str| {
        report
            .rows()
            .filter(|(n, _)| n.starts_with(prefix))
            .filter_map(|(n, r)| r.rel_l2.map(|e| (e, n.to_string())))
            .fold((0.0, String::new()), |a, b| if b.0 > a.0 { b } else { a })
    };
    for prefix in ["video.", "prefill.", "action.", "infer.video.", "infer.action."] {
        println!("bf16 worst {prefix:<14} {:?}", worst(prefix));
    }
    let failed: Vec<_> =
        report.rows().filter(|(_, r)| r.status == Status::Failed).map(|(n, r)| format!("{n} {:?}", r.rel_l2)).collect();
    assert!(failed.is_empty(), "{failed:#?}");
    assert!(worst("infer.action.final").0 < 2e-2);
}
