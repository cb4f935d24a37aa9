//! Cosmos's T5 encoder wrapper on a tiny random T5 config (there is no T5 golden folder: the
//! model is candle-transformers' `t5` as is, so the checks are the wrapper's padding, that its
//! real rows are candle's output, and the strict HF-key loading).

use std::collections::HashMap;

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::t5;
use wamachine_core::checkpoint::{CheckpointError, MetaBackend, RandomBackend};
use wamachine_text::{t5_11b, t5_config_from_json, LoadError, T5Encoder, TextEncoder, Tokens};

/// t5-11b's shape family (ReLU FFN, shared bias), tiny: d_model 32, 4 heads × 16 (inner 64 ≠
/// d_model, as in t5-11b), d_ff 48, 2 layers.
fn tiny() -> t5::Config {
    t5::Config { vocab_size: 60, d_model: 32, d_kv: 16, d_ff: 48, num_layers: 2, num_heads: 4, ..t5_11b() }
}

fn random_vb() -> VarBuilder<'static> {
    RandomBackend::new(11).var_builder(DType::F32, &Device::Cpu)
}

fn tokens(real: &[u32], text_len: usize) -> Tokens {
    let mut ids = real.to_vec();
    ids.resize(text_len, 0);
    Tokens::new(ids, real.len())
}

const PROMPT: [u32; 7] = [13, 7, 42, 5, 19, 33, 1];

#[test]
fn encode_is_candles_output_then_zero_rows() {
    let ours = T5Encoder::new(&tiny(), random_vb()).unwrap();
    let mut candle = t5::T5EncoderModel::load(random_vb(), &tiny()).unwrap();
    let out = ours.encode(&tokens(&PROMPT, 512)).unwrap();
    assert_eq!(out.dims(), &[1, 512, 32]);
    let want = candle.forward(&Tensor::new(&[PROMPT], &Device::Cpu).unwrap()).unwrap();
    assert_eq!(out.i((.., 0..7)).unwrap().to_vec3::<f32>().unwrap(), want.to_vec3::<f32>().unwrap());
    assert_eq!(out.i((.., 7..)).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    // every real row is a non-trivial embedding
    let norms = out.i((0, 0..7)).unwrap().sqr().unwrap().sum(1).unwrap().to_vec1::<f32>().unwrap();
    assert!(norms.iter().all(|&n| n > 0.1), "{norms:?}");
    // the pad ids after the prompt never reach the encoder
    let mut other_pads = PROMPT.to_vec();
    other_pads.resize(512, 9);
    let again = ours.encode(&Tokens::new(other_pads, 7)).unwrap();
    assert_eq!(again.to_vec3::<f32>().unwrap(), out.to_vec3::<f32>().unwrap());
}

/// A full HF T5 checkpoint (decoder, tied `lm_head`, `encoder.embed_tokens` copy) loads strictly
/// through the key map; a copy that differs from `shared` is refused, not silently dropped.
#[test]
fn hf_checkpoint_loads_strictly_through_the_keymap() {
    let meta = MetaBackend::new();
    T5Encoder::new(&tiny(), meta.var_builder(DType::F32, &Device::Cpu)).unwrap();
    let random = RandomBackend::new(11);
    let mut tensors: HashMap<String, Tensor> = meta
        .requests()
        .into_iter()
        .map(|(k, r)| (k.clone(), random.tensor(&k, &r.shape.into(), DType::F32, &Device::Cpu).unwrap()))
        .collect();
    let shared = tensors["shared.weight"].clone();
    tensors.insert("encoder.embed_tokens.weight".into(), shared.clone());
    tensors.insert("lm_head.weight".into(), shared.clone());
    tensors.insert("decoder.embed_tokens.weight".into(), shared.clone());
    tensors.insert(
        "decoder.block.0.layer.0.SelfAttention.q.weight".into(),
        Tensor::ones((64, 32), DType::F32, &Device::Cpu).unwrap(),
    );
    let path = format!("{}/t5_full.safetensors", env!("CARGO_TARGET_TMPDIR"));
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let loaded = T5Encoder::load(&tiny(), &path, DType::F32, &Device::Cpu).unwrap();
    assert!(loaded.id().starts_with("t5:") && loaded.id().ends_with("t5_full.safetensors:F32"), "{}", loaded.id());
    let reference = T5Encoder::new(&tiny(), random_vb()).unwrap();
    let t = tokens(&PROMPT, 16);
    assert_eq!(
        loaded.encode(&t).unwrap().to_vec3::<f32>().unwrap(),
        reference.encode(&t).unwrap().to_vec3::<f32>().unwrap()
    );

    tensors.insert("encoder.embed_tokens.weight".into(), (shared * 2.0).unwrap());
    candle_core::safetensors::save(&tensors, &path).unwrap();
    match T5Encoder::load(&tiny(), &path, DType::F32, &Device::Cpu) {
        Err(LoadError::Checkpoint(CheckpointError::AliasNotShared { alias, canonical, .. })) => {
            assert_eq!((alias.as_str(), canonical.as_str()), ("encoder.embed_tokens.weight", "shared.weight"));
        }
        other => panic!("expected AliasNotShared, got {:?}", other.err()),
    }
}

#[test]
fn config_from_hf_json() {
    // google-t5/t5-11b's config.json fields (it has no `feed_forward_proj`: ReLU, not gated)
    let json = serde_json::json!({
        "d_ff": 65536, "d_kv": 128, "d_model": 1024, "decoder_start_token_id": 0, "dropout_rate": 0.1,
        "eos_token_id": 1, "initializer_factor": 1.0, "is_encoder_decoder": true, "layer_norm_epsilon": 1e-06,
        "model_type": "t5", "n_positions": 512, "num_heads": 128, "num_layers": 24, "output_past": true,
        "pad_token_id": 0, "relative_attention_num_buckets": 32, "vocab_size": 32128
    });
    let cfg = t5_config_from_json(&json).unwrap();
    let want = t5_11b();
    assert_eq!(
        (cfg.d_model, cfg.d_kv, cfg.d_ff, cfg.num_heads, cfg.num_layers, cfg.vocab_size),
        (want.d_model, want.d_kv, want.d_ff, want.num_heads, want.num_layers, want.vocab_size)
    );
    assert_eq!((cfg.relative_attention_max_distance, cfg.feed_forward_proj.gated), (128, false));
    let err = t5_config_from_json(&serde_json::json!({"d_model": 8})).unwrap_err().to_string();
    assert!(err.contains("missing field"), "{err}");
}

#[test]
fn f16_is_refused() {
    let err = T5Encoder::load(&tiny(), "no-such-file.safetensors", DType::F16, &Device::Cpu).err();
    assert!(matches!(err, Some(LoadError::Dtype(DType::F16))));
}
