//! The golden rows of `tests/golden/vae21` and `tests/golden/vae22` (official code, CPU,
//! float32) through `verify`, plus the whole-chain trace of every recorded stage.

use std::time::Instant;

use candle_core::{DType, Device};
use candle_core::{IndexOp, Tensor};
use wamachine_core::golden::{compare, Golden, Report, Status, Tolerances};
use wamachine_vae::{load_golden, Config, Trace};

fn dir(name: &str) -> String {
    format!("{}/../../tests/golden/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// The pure inputs: nothing to compute.
const INPUTS: [&str; 4] = ["f1.dec.z", "f1.x", "fm.dec.z", "fm.x"];

fn check_folder(name: &str) {
    let golden = Golden::open(dir(name)).unwrap();
    let mut report = Report::new(&golden, Tolerances::default());
    let start = Instant::now();
    wamachine_vae::verify(&golden, &mut report).unwrap();
    println!("{name}: verify took {:.2} s\n{report}", start.elapsed().as_secs_f64());
    for group in ["enc.", "z", "dec.", "dec.out"] {
        for case in ["f1.", "fm."] {
            let pattern = format!("{case}{group}");
            let (n, e, m) = report.worst_where(|name| name.contains(&pattern)).unwrap();
            println!("{name} worst {case}{group}* rel_l2 {e:.3e} ({n}, max_abs {m:.3e})");
        }
    }
    assert_eq!(report.count(Status::Failed), 0, "{report}");
    assert_eq!(report.count(Status::NotSupported), 0, "{report}");
    let inputs: Vec<&str> = report.rows().filter(|(_, r)| r.status == Status::Input).map(|(n, _)| n).collect();
    assert_eq!(inputs, INPUTS);
    // the resumed encode of the 9-frame case has a row of its own, checked against `fm.z`
    let resumed: Vec<&str> = report.rows().filter(|(_, r)| r.status == Status::Passed).map(|(n, _)| n).collect();
    assert!(resumed.contains(&"fm.z.resumed"), "{report}");
}

#[test]
fn vae21_verify_passes_every_computed_row() {
    check_folder("vae21");
}

#[test]
fn vae22_verify_passes_every_computed_row() {
    check_folder("vae22");
}

/// Every stage of one whole encode / decode (not fed the golden inputs of each stage) is
/// within the trajectory tolerance, 1e-4.
fn whole_chain(name: &str) {
    let golden = Golden::open(dir(name)).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let vae = load_golden(golden.dir(), &cfg, DType::F32, &Device::Cpu).unwrap();
    let mut worst = (0.0, String::new());
    let mut rows = 0;
    for case in ["f1", "fm"] {
        let mut trace = Trace::new();
        vae.encode_traced(golden.tensor(&format!("{case}.x")).unwrap(), &mut trace).unwrap();
        vae.decode_traced(golden.tensor(&format!("{case}.dec.z")).unwrap(), &mut trace).unwrap();
        for (stage, tensor) in trace.iter() {
            let row = format!("{case}.{stage}");
            let (_, rel) = compare(tensor, golden.tensor(&row).unwrap()).unwrap();
            assert!(rel <= 1e-4, "{row}: rel_l2 {rel:.3e}");
            rows += 1;
            if rel > worst.0 {
                worst = (rel, row);
            }
        }
    }
    // every golden row but the inputs appears in the trace
    assert_eq!(rows + INPUTS.len(), golden.names().len());
    println!("{name}: whole-chain worst rel_l2 {:.3e} ({})", worst.0, worst.1);
}

#[test]
fn vae21_whole_chain_stages_match() {
    whole_chain("vae21");
}

#[test]
fn vae22_whole_chain_stages_match() {
    whole_chain("vae22");
}

/// The golden model's encode of frames 0..5, resumed over 5..9 and again over 4 more frames,
/// equals the whole encode of the 9 and the 13 frames, and the golden `fm.z`.
fn resumed_encode(name: &str) {
    let golden = Golden::open(dir(name)).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let vae = load_golden(golden.dir(), &cfg, DType::F32, &Device::Cpu).unwrap();
    let x9 = golden.tensor("fm.x").unwrap();
    // 4 more frames: the last 4 in reverse order
    let more: Vec<Tensor> = (5..9).rev().map(|t| x9.i((.., .., t..t + 1)).unwrap()).collect();
    let x13 = Tensor::cat(&[x9.clone(), Tensor::cat(&more, 2).unwrap()], 2).unwrap();
    let whole = vae.encode(&x13).unwrap();
    let (z0, state) = vae.encode_prefix(&x9.i((.., .., 0..5)).unwrap()).unwrap();
    let (z1, state) = vae.encode_resume(&state, &x9.i((.., .., 5..9)).unwrap()).unwrap();
    let (z2, _) = vae.encode_resume(&state, &x13.i((.., .., 9..13)).unwrap()).unwrap();
    let nine = Tensor::cat(&[&z0, &z1], 2).unwrap();
    let e_prefix = compare(&z0, &whole.i((.., .., 0..2)).unwrap()).unwrap().1;
    let e_first = compare(&z1, &whole.i((.., .., 2..3)).unwrap()).unwrap().1;
    let e_second = compare(&z2, &whole.i((.., .., 3..4)).unwrap()).unwrap().1;
    let e_nine = compare(&nine, &vae.encode(x9).unwrap()).unwrap().1;
    let e_golden = compare(&nine, golden.tensor("fm.z").unwrap()).unwrap().1;
    println!(
        "{name}: resumed vs whole encode rel prefix {e_prefix:.2e}, 5..9 {e_first:.2e}, 9..13 {e_second:.2e}, \
         0..9 {e_nine:.2e}; vs golden fm.z {e_golden:.2e}"
    );
    assert!(e_prefix.max(e_first).max(e_second).max(e_nine) <= 1e-6);
    assert!(e_golden <= 1e-4);
}

#[test]
fn vae21_resumed_encode_matches_the_whole_encode() {
    resumed_encode("vae21");
}

#[test]
fn vae22_resumed_encode_matches_the_whole_encode() {
    resumed_encode("vae22");
}
