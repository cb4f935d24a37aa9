//! Full-size construction on the meta path (no weights, no memory): parameter counts and key
//! sets of umT5-XXL (Fast-WAM, Motus) and the T5-11B encoder (Cosmos Policy).

use candle_core::{DType, Device};
use wamachine_core::checkpoint::MetaBackend;
use wamachine_text::{t5_11b, Config, T5Encoder, Umt5Encoder};

/// umT5-XXL (spec encoders §1): per layer q, k, v, o 4·4096·4096 = 67 108 864, FFN
/// gate.0 + fc1 + fc2 3·4096·10240 = 125 829 120, norms 2·4096, own position table 32·64 = 2048:
/// 192 948 224; × 24 layers + final norm 4096 = 4 630 761 472 non-embedding (≈ 4.63 B), plus the
/// embedding 256384·4096 = 1 050 148 864 (≈ 1.05 B).
#[test]
fn umt5_xxl_parameter_count() {
    let cfg = Config::umt5_xxl();
    let meta = MetaBackend::new();
    let model = Umt5Encoder::new(&cfg, meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    let layer = 4 * 4096 * 4096 + 3 * 4096 * 10240 + 2 * 4096 + 32 * 64;
    assert_eq!(layer, 192_948_224);
    let embedding = 256_384 * 4096;
    let non_embedding = 24 * layer + 4096;
    assert_eq!((embedding, non_embedding), (1_050_148_864, 4_630_761_472));
    assert_eq!(meta.param_count(), embedding + non_embedding);
    let requests = meta.requests();
    // 1 embedding + 24 × (norm1, q, k, v, o, norm2, gate.0, fc1, fc2, pos_embedding) + norm
    assert_eq!(requests.len(), 1 + 24 * 10 + 1);
    assert_eq!(requests["token_embedding.weight"].shape, vec![256_384, 4096]);
    assert_eq!(requests["blocks.23.pos_embedding.embedding.weight"].shape, vec![32, 64]);
    // the position tables are kept in f32 whatever the model dtype
    assert_eq!(requests["blocks.0.pos_embedding.embedding.weight"].dtype, DType::F32);
    assert_eq!(requests["blocks.0.ffn.gate.0.weight"].dtype, DType::BF16);
    assert_eq!(model.blocks().len(), 24);
}

/// T5-11B encoder (spec encoders §1): per layer q, k, v, o 4·1024·16384 = 67 108 864, ReLU FFN
/// wi + wo 2·1024·65536 = 134 217 728, norms 2·1024: 201 328 640; × 24 + block 0's shared
/// table 32·128 + final norm 1024 = 4 831 892 480 non-embedding (≈ 4.8 B), plus
/// `shared` 32128·1024 = 32 899 072.
#[test]
fn t5_11b_encoder_parameter_count() {
    let meta = MetaBackend::new();
    T5Encoder::new(&t5_11b(), meta.var_builder(DType::BF16, &Device::Cpu)).unwrap();
    let layer = 4 * 1024 * 16384 + 2 * 1024 * 65536 + 2 * 1024;
    assert_eq!(layer, 201_328_640);
    let non_embedding = 24 * layer + 32 * 128 + 1024;
    assert_eq!(non_embedding, 4_831_892_480);
    assert_eq!(meta.param_count(), 32_128 * 1024 + non_embedding);
    let requests = meta.requests();
    // shared + 24 × (q, k, v, o, layer_norm, wi, wo, layer_norm) + the bias table + final norm
    assert_eq!(requests.len(), 1 + 24 * 8 + 1 + 1);
    assert!(requests.contains_key("encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"));
    assert!(!requests.contains_key("encoder.block.1.layer.0.SelfAttention.relative_attention_bias.weight"));
    assert_eq!(requests["encoder.block.23.layer.1.DenseReluDense.wi.weight"].shape, vec![65_536, 1024]);
}
