//! `InstructionCache`: one encoder call per instruction across replans and episodes.

mod common;

use std::cell::Cell;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::RandomBackend;
use wamachine_text::{
    CacheError, Clean, Config, InstructionCache, TextEncoder, TextTokenizer, TokenizerConfig, Tokens, Umt5Encoder,
};

/// Counts its calls; row r of the output is `[id_r, r]` for real tokens, zeros after.
struct Counting {
    calls: Cell<usize>,
    fail_on: Option<u32>,
}

impl TextEncoder for Counting {
    fn id(&self) -> &str {
        "counting"
    }

    fn encode(&self, tokens: &Tokens) -> candle_core::Result<Tensor> {
        self.calls.set(self.calls.get() + 1);
        if self.fail_on.is_some_and(|id| tokens.real_ids().contains(&id)) {
            candle_core::bail!("refused");
        }
        let rows: Vec<f32> = (0..tokens.text_len())
            .flat_map(|r| if r < tokens.real_len() { [tokens.ids()[r] as f32, r as f32] } else { [0.0, 0.0] })
            .collect();
        Tensor::from_vec(rows, (1, tokens.text_len(), 2), &Device::Cpu)
    }
}

fn cache(fail_on: Option<u32>) -> (tempfile::TempDir, InstructionCache<Counting>) {
    let dir = tempfile::tempdir().unwrap();
    let tok = TextTokenizer::from_file(
        common::write_tokenizer(dir.path(), true),
        TokenizerConfig { text_len: 8, clean: Clean::Whitespace },
    )
    .unwrap();
    (dir, InstructionCache::new(tok, Counting { calls: Cell::new(0), fail_on }))
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.squeeze(0).unwrap().to_vec2::<f32>().unwrap()
}

#[test]
fn one_encoder_call_per_instruction_across_replans_and_episodes() {
    let (_dir, mut cache) = cache(None);
    let tasks = ["pick up the black bowl", "pick up the bowl"];
    let first = cache.embed(tasks[0]).unwrap();
    assert_eq!(rows(&first)[..3], [vec![3., 0.], vec![4., 1.], vec![5., 2.]]);
    assert_eq!(rows(&first)[6], vec![0., 0.]);
    // 3 episodes alternating the two tasks, 5 replans each
    for episode in 0..3 {
        for _replan in 0..5 {
            let e = cache.embed(tasks[episode % 2]).unwrap();
            assert_eq!(e.dims(), &[1, 8, 2]);
        }
    }
    assert_eq!(cache.encoder().calls.get(), 2);
    assert_eq!(rows(&cache.embed(tasks[0]).unwrap()), rows(&first));
    assert_eq!(cache.len(), 2);
    assert!(cache.contains(tasks[1]) && !cache.contains("open the drawer"));
    // keys are the instruction strings as given: a respaced string is a new entry (same tokens)
    let respaced = cache.embed("pick  up the black bowl").unwrap();
    assert_eq!((cache.encoder().calls.get(), rows(&respaced)), (3, rows(&first)));
    cache.clear();
    assert!(cache.is_empty());
    cache.embed(tasks[0]).unwrap();
    assert_eq!(cache.encoder().calls.get(), 4);
}

#[test]
fn precomputed_embeddings_need_no_encoder() {
    let (_dir, mut cache) = cache(None);
    let stored = Tensor::ones((1, 8, 2), DType::F32, &Device::Cpu).unwrap();
    assert!(cache.insert("open the drawer", stored.clone()).unwrap().is_none());
    assert_eq!(rows(&cache.embed("open the drawer").unwrap()), rows(&stored));
    assert_eq!(cache.encoder().calls.get(), 0);
    let bad = Tensor::ones((1, 7, 2), DType::F32, &Device::Cpu).unwrap();
    let err = cache.insert("close the drawer", bad).unwrap_err();
    assert!(matches!(err, CacheError::Shape { text_len: 8, .. }), "{err}");
    assert!(!cache.contains("close the drawer"));
}

#[test]
fn a_failed_encode_is_not_cached() {
    let (_dir, mut cache) = cache(Some(6)); // refuses `▁black`
    let err = cache.embed("the black bowl").unwrap_err();
    assert!(err.to_string().contains("encoder `counting` on \"the black bowl\": refused"), "{err}");
    assert!(cache.embed("the black bowl").is_err());
    assert_eq!((cache.encoder().calls.get(), cache.len()), (2, 0));
}

/// The real umT5 encoder (random weights) behind the cache: the cached embedding is the encoder's
/// output of the tokenizer's ids, and its key names the encoder.
#[test]
fn with_the_umt5_encoder() {
    let cfg = Config {
        vocab: 40,
        dim: 16,
        dim_attn: 16,
        dim_ffn: 24,
        num_heads: 2,
        num_layers: 2,
        num_buckets: 8,
        max_distance: 16,
        eps: 1e-6,
    };
    let model = Umt5Encoder::new(&cfg, RandomBackend::new(3).var_builder(DType::F32, &Device::Cpu)).unwrap();
    assert_eq!(model.id(), "umt5");
    let dir = tempfile::tempdir().unwrap();
    let tok = TextTokenizer::from_file(common::write_tokenizer(dir.path(), true), TokenizerConfig::fastwam()).unwrap();
    let want = model.encode(&tok.encode("pick up the black bowl").unwrap()).unwrap();
    let mut cache = InstructionCache::new(tok, model);
    let got = cache.embed("pick up the black bowl").unwrap();
    assert_eq!(got.dims(), &[1, 128, 16]);
    assert_eq!(rows(&got), rows(&want));
}
