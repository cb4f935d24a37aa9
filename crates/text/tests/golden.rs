//! The golden rows of `tests/golden/umt5` (Wan's `T5Encoder`, float32, CPU; Wan-format files)
//! through `verify`, plus a whole-chain run in which every layer gets our own previous output.

use std::time::Instant;

use candle_core::{DType, Device};
use wamachine_core::golden::{compare, Golden, Report, Status, Tolerances};
use wamachine_text::{key_mask, load_golden, Config, TextEncoder, Tokens};

fn dir() -> String {
    format!("{}/../../tests/golden/umt5", env!("CARGO_MANIFEST_DIR"))
}

fn golden() -> Golden {
    Golden::open_with(dir(), "wan_io.safetensors").unwrap()
}

#[test]
fn verify_passes_every_row() {
    let golden = golden();
    let mut report = Report::new(&golden, Tolerances::default());
    let start = Instant::now();
    wamachine_text::verify(&golden, &mut report).unwrap();
    println!("umt5: verify took {:.3} s\n{report}", start.elapsed().as_secs_f64());
    for group in
        ["embeddings", "relative_position_bucket", "position_bias", "attn_residual", ".output", "last_hidden_state"]
    {
        let (n, e, m) = report.worst_where(|name| name.contains(group)).unwrap();
        println!("umt5 worst {group} rel_l2 {e:.3e} ({n}, max_abs {m:.3e})");
    }
    assert_eq!(report.count(Status::Failed), 0, "{report}");
    assert_eq!(report.count(Status::NotSupported), 0, "{report}");
    assert_eq!(report.count(Status::Input), 2);
    assert_eq!(report.count(Status::Passed), golden.names().len() - 2);
}

/// The HF-named `io.safetensors` holds the same values (README: bit for bit), so it verifies too.
#[test]
fn hf_io_verifies_the_same() {
    let golden = Golden::open(dir()).unwrap();
    let mut report = Report::new(&golden, Tolerances::default());
    wamachine_text::verify(&golden, &mut report).unwrap();
    assert_eq!(report.count(Status::Failed), 0, "{report}");
}

/// No golden input fed between layers: every layer row within 1e-5 of our own chain.
#[test]
fn whole_chain_matches_every_layer() {
    let golden = golden();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let model = load_golden(golden.dir(), &cfg, DType::F32, &Device::Cpu).unwrap();
    let ids = golden.tensor("input_ids").unwrap();
    let mask = key_mask(golden.tensor("attention_mask").unwrap()).unwrap();
    let buckets = model.buckets(ids.dim(1).unwrap()).unwrap();
    let mut x = model.embed(ids).unwrap();
    let mut worst = (0.0, String::new());
    for (i, block) in model.blocks().iter().enumerate() {
        let (h, y) = block.forward_parts(&x, &buckets, Some(&mask)).unwrap();
        for (name, t) in [("attn_residual", &h), ("output", &y)] {
            let row = format!("layer.{i}.{name}");
            let (_, rel) = compare(t, golden.tensor(&row).unwrap()).unwrap();
            assert!(rel <= 1e-5, "{row}: rel_l2 {rel:.3e}");
            if rel > worst.0 {
                worst = (rel, row);
            }
        }
        x = y;
    }
    let (_, rel) = compare(&model.final_norm(&x).unwrap(), golden.tensor("last_hidden_state").unwrap()).unwrap();
    assert!(rel <= 1e-5, "last_hidden_state: {rel:.3e}");
    println!("umt5 whole chain: worst layer rel_l2 {:.3e} ({}), last_hidden_state {rel:.3e}", worst.0, worst.1);
}

/// `encode` (real tokens only, zero rows after) against the golden masked batch: the real rows
/// of both sequences, zeros after them.
#[test]
fn encode_keeps_the_real_rows_and_zeros_the_rest() {
    let golden = golden();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let model = load_golden(golden.dir(), &cfg, DType::F32, &Device::Cpu).unwrap();
    let ids = golden.tensor("input_ids").unwrap().to_dtype(DType::U32).unwrap().to_vec2::<u32>().unwrap();
    let mask = golden.tensor("attention_mask").unwrap().to_vec2::<i64>().unwrap();
    let last = golden.tensor("last_hidden_state").unwrap();
    let text_len = 16;
    for (b, (row, m)) in ids.iter().zip(&mask).enumerate() {
        let len = m.iter().filter(|&&v| v != 0).count();
        assert_eq!(len, [12, 8][b]);
        let mut padded = row[..len].to_vec();
        padded.resize(text_len, 0);
        let out = model.encode(&Tokens::new(padded, len)).unwrap();
        assert_eq!(out.dims(), &[1, text_len, cfg.dim]);
        let real = out.narrow(1, 0, len).unwrap().squeeze(0).unwrap();
        let want = last.get(b).unwrap().narrow(0, 0, len).unwrap();
        let (max_abs, rel) = compare(&real, &want).unwrap();
        assert!(rel <= 1e-5, "sequence {b}: rel_l2 {rel:.3e}, max_abs {max_abs:.3e}");
        let tail = out.narrow(1, len, text_len - len).unwrap();
        assert_eq!(tail.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    }
}
