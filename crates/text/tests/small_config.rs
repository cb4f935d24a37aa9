//! A second, random umT5 config (attention width ≠ model width, 16 buckets, max distance 20,
//! sequences past saturation): shapes and invariants, and a cross-check against candle's own
//! `t5` encoder, which is classic T5 — equal to umT5 exactly when every layer's position table
//! is block 0's.

use std::collections::HashMap;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::t5;
use wamachine_core::checkpoint::{MetaBackend, RandomBackend};
use wamachine_core::golden::compare;
use wamachine_text::{Config, TextEncoder, Tokens, Umt5Encoder};

fn cfg() -> Config {
    Config {
        vocab: 97,
        dim: 48,
        dim_attn: 24,
        dim_ffn: 40,
        num_heads: 3,
        num_layers: 2,
        num_buckets: 16,
        max_distance: 20,
        eps: 1e-6,
    }
}

/// Every tensor of the model under Wan's keys, drawn by `RandomBackend` (seed 7).
fn random_weights(cfg: &Config) -> HashMap<String, Tensor> {
    let meta = MetaBackend::new();
    Umt5Encoder::new(cfg, meta.var_builder(DType::F32, &Device::Cpu)).unwrap();
    let random = RandomBackend::new(7);
    meta.requests()
        .into_iter()
        .map(|(key, r)| {
            let t = random.tensor(&key, &r.shape.clone().into(), DType::F32, &Device::Cpu).unwrap();
            (key, t)
        })
        .collect()
}

fn model(weights: &HashMap<String, Tensor>) -> Umt5Encoder {
    Umt5Encoder::new(&cfg(), VarBuilder::from_tensors(weights.clone(), DType::F32, &Device::Cpu)).unwrap()
}

fn ids(len: usize, seed: u32) -> Vec<u32> {
    (0..len as u32).map(|i| 2 + (i * 37 + seed * 11) % 95).collect()
}

fn rel(a: &Tensor, b: &Tensor) -> f64 {
    compare(a, b).unwrap().1
}

#[test]
fn padded_masked_batch_equals_unpadded_runs() {
    let m = model(&random_weights(&cfg()));
    let (l, short) = (40, 25);
    let long = ids(l, 1);
    let mut padded = ids(short, 2);
    padded.resize(l, 0);
    let batch = Tensor::new(vec![long.clone(), padded.clone()], &Device::Cpu).unwrap();
    let mask = Tensor::new(vec![vec![1u32; l], (0..l).map(|i| u32::from(i < short)).collect()], &Device::Cpu).unwrap();
    let out = m.forward(&batch, Some(&mask)).unwrap();
    assert_eq!(out.dims(), &[2, l, 48]);
    let alone0 = m.forward(&Tensor::new(vec![long], &Device::Cpu).unwrap(), None).unwrap();
    let alone1 = m.forward(&Tensor::new(vec![padded[..short].to_vec()], &Device::Cpu).unwrap(), None).unwrap();
    assert!(rel(&out.i(0..1).unwrap(), &alone0) < 1e-6);
    let e = rel(&out.i((1..2, 0..short)).unwrap(), &alone1);
    assert!(e < 1e-6, "real rows of the padded sequence: {e:.3e}");
    // without the mask the pad tokens are attended to and the real rows change
    let unmasked = m.forward(&batch, None).unwrap();
    assert!(rel(&unmasked.i((1..2, 0..short)).unwrap(), &alone1) > 1e-3);
}

#[test]
fn encode_rows_do_not_depend_on_the_text_length() {
    let m = model(&random_weights(&cfg()));
    let real = ids(30, 3);
    let enc = |text_len: usize| {
        let mut padded = real.clone();
        padded.resize(text_len, 0);
        m.encode(&Tokens::new(padded, real.len())).unwrap()
    };
    let (a, b) = (enc(32), enc(64));
    assert_eq!((a.dims(), b.dims()), (&[1, 32, 48][..], &[1, 64, 48][..]));
    assert_eq!(
        a.i((.., 0..30)).unwrap().to_vec3::<f32>().unwrap(),
        b.i((.., 0..30)).unwrap().to_vec3::<f32>().unwrap()
    );
    assert_eq!(b.i((.., 30..)).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    assert!(a.i((.., 29)).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
}

/// bias[h, i, j] depends on j − i only, and saturates per direction past `max_distance`.
#[test]
fn position_bias_is_toeplitz_and_saturates() {
    let m = model(&random_weights(&cfg()));
    let l = 50;
    let bias = m.blocks()[1].position_bias(&m.buckets(l).unwrap()).unwrap();
    assert_eq!(bias.dims(), &[1, 3, l, l]);
    let b = bias.squeeze(0).unwrap().to_vec3::<f32>().unwrap();
    for (h, bh) in b.iter().enumerate() {
        for i in 0..l {
            for j in 0..l {
                let (i0, j0) = if j >= i { (0, j - i) } else { (i - j, 0) };
                assert_eq!(bh[i][j], bh[i0][j0], "head {h} ({i}, {j})");
            }
        }
        // 16 buckets: 8 per direction, 4 exact; distances ≥ max_distance share the last bucket
        assert_eq!(bh[0][20], bh[0][49]);
        assert_eq!(bh[20][0], bh[49][0]);
        assert_ne!(bh[0][1], bh[1][0]);
    }
    // the two layers have their own tables
    let b0 = m.blocks()[0].position_bias(&m.buckets(l).unwrap()).unwrap();
    assert!(rel(&b0, &bias) > 0.1);
}

/// Wan names → HF names of candle's `t5` (README key table).
fn to_hf(weights: &HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    weights
        .iter()
        .filter_map(|(key, t)| {
            let hf = match key.split('.').collect::<Vec<_>>().as_slice() {
                ["token_embedding", "weight"] => "shared.weight".to_string(),
                ["norm", "weight"] => "encoder.final_layer_norm.weight".to_string(),
                ["blocks", i, rest @ ..] => {
                    let sub = match rest {
                        ["attn", p, "weight"] => format!("layer.0.SelfAttention.{p}.weight"),
                        ["norm1", "weight"] => "layer.0.layer_norm.weight".into(),
                        ["norm2", "weight"] => "layer.1.layer_norm.weight".into(),
                        ["ffn", "gate", "0", "weight"] => "layer.1.DenseReluDense.wi_0.weight".into(),
                        ["ffn", "fc1", "weight"] => "layer.1.DenseReluDense.wi_1.weight".into(),
                        ["ffn", "fc2", "weight"] => "layer.1.DenseReluDense.wo.weight".into(),
                        ["pos_embedding", "embedding", "weight"] if *i == "0" => {
                            "layer.0.SelfAttention.relative_attention_bias.weight".into()
                        }
                        ["pos_embedding", "embedding", "weight"] => return None,
                        other => panic!("unmapped key {other:?}"),
                    };
                    format!("encoder.block.{i}.{sub}")
                }
                other => panic!("unmapped key {other:?}"),
            };
            Some((hf, t.clone()))
        })
        .collect()
}

#[test]
fn equals_candle_t5_when_every_layer_has_block_0s_table_and_differs_otherwise() {
    let cfg = cfg();
    let mut weights = random_weights(&cfg);
    let input = Tensor::new(vec![ids(45, 4)], &Device::Cpu).unwrap();
    let per_layer = model(&weights).forward(&input, None).unwrap();

    let t5_cfg = t5::Config {
        vocab_size: cfg.vocab,
        d_model: cfg.dim,
        d_kv: cfg.head_dim(),
        d_ff: cfg.dim_ffn,
        num_layers: cfg.num_layers,
        num_heads: cfg.num_heads,
        relative_attention_num_buckets: cfg.num_buckets,
        relative_attention_max_distance: cfg.max_distance,
        layer_norm_epsilon: cfg.eps,
        feed_forward_proj: t5::ActivationWithOptionalGating { gated: true, activation: candle_nn::Activation::NewGelu },
        ..t5::Config::default()
    };
    let hf = VarBuilder::from_tensors(to_hf(&weights), DType::F32, &Device::Cpu);
    let classic = t5::T5EncoderModel::load(hf, &t5_cfg).unwrap().forward(&input).unwrap();

    // umT5 with its own tables is not classic T5 ...
    assert!(rel(&per_layer, &classic) > 1e-3);
    // ... and is, once block 1 gets block 0's table
    let table0 = weights["blocks.0.pos_embedding.embedding.weight"].clone();
    weights.insert("blocks.1.pos_embedding.embedding.weight".into(), table0);
    let shared = model(&weights).forward(&input, None).unwrap();
    let e = rel(&shared, &classic);
    println!("umT5 with shared tables vs candle t5: rel_l2 {e:.3e}");
    assert!(e < 1e-5, "rel_l2 {e:.3e}");
}

/// bf16 speed path against the f32 reference on the same weights: ≈ 2.2e-2 here, dominated by
/// the bf16 rounding of q and k feeding the unscaled logits (≈ 9e-3 after one attention).
#[test]
fn bf16_tracks_f32() {
    let weights = random_weights(&cfg());
    let f32_model = model(&weights);
    let bf16 = Umt5Encoder::new(&cfg(), VarBuilder::from_tensors(weights, DType::BF16, &Device::Cpu)).unwrap();
    assert_eq!(bf16.dtype(), DType::BF16);
    let input = Tensor::new(vec![ids(33, 5)], &Device::Cpu).unwrap();
    let reference = f32_model.forward(&input, None).unwrap();
    let fast = bf16.forward(&input, None).unwrap();
    assert_eq!(fast.dtype(), DType::BF16);
    let e = rel(&fast, &reference);
    println!("bf16 vs f32: rel_l2 {e:.3e}");
    assert!(e < 3e-2, "rel_l2 {e:.3e}");
}
