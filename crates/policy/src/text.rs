//! Instruction → text embedding, once per distinct instruction: [`InstructionEncoder`] is what a
//! [`crate::WamPolicy`] holds; [`TextStage`] implements it with a tokenizer and a text encoder
//! (T5 for Cosmos, umT5 for Fast-WAM and Motus) behind an [`InstructionCache`].

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use candle_core::Tensor;
use wamachine_text::{InstructionCache, TextEncoder, TextTokenizer, Tokens};

use crate::error::Result;

/// The text embedding of a prompt, kept per distinct prompt.
pub trait InstructionEncoder: Send {
    /// `[1, L, D]`, computed on the first request of `prompt` only.
    fn embed(&mut self, prompt: &str) -> Result<Tensor>;

    /// Encoder calls so far (one per distinct prompt).
    fn encodes(&self) -> usize;
}

/// A text encoder that counts its calls.
struct CountingEncoder<E> {
    inner: E,
    calls: Arc<AtomicUsize>,
}

impl<E: TextEncoder> TextEncoder for CountingEncoder<E> {
    fn id(&self) -> &str {
        self.inner.id()
    }

    fn encode(&self, tokens: &Tokens) -> candle_core::Result<Tensor> {
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.inner.encode(tokens)
    }
}

/// Tokenizer + encoder + per-instruction cache.
pub struct TextStage<E> {
    cache: InstructionCache<CountingEncoder<E>>,
    calls: Arc<AtomicUsize>,
}

impl<E: TextEncoder> TextStage<E> {
    pub fn new(tokenizer: TextTokenizer, encoder: E) -> Self {
        let calls = Arc::<AtomicUsize>::default();
        Self {
            cache: InstructionCache::new(tokenizer, CountingEncoder { inner: encoder, calls: calls.clone() }),
            calls,
        }
    }

    /// Stores a precomputed embedding (e.g. Cosmos Policy's `libero_t5_embeddings.pkl`).
    pub fn insert(&mut self, prompt: &str, embedding: Tensor) -> Result<()> {
        self.cache.insert(prompt, embedding)?;
        Ok(())
    }
}

impl<E: TextEncoder + Send> InstructionEncoder for TextStage<E> {
    fn embed(&mut self, prompt: &str) -> Result<Tensor> {
        Ok(self.cache.embed(prompt)?)
    }

    fn encodes(&self) -> usize {
        self.calls.load(Ordering::Relaxed)
    }
}
