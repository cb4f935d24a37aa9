//! [`InstructionCache`]: text embeddings computed once per instruction and reused across
//! replans and episodes (the official loops re-encode the constant prompt every replan).

use std::collections::HashMap;

use candle_core::Tensor;

use crate::encoder::TextEncoder;
use crate::tokenizer::{TextTokenizer, TokenizerError};

/// Why an instruction could not be embedded or an embedding not stored.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
    #[error("encoder `{encoder}` on {instruction:?}: {source}")]
    Encode { encoder: String, instruction: String, source: Box<candle_core::Error> },
    #[error("embedding of {instruction:?} has shape {shape:?}; the tokenizer's layout is [1, {text_len}, dim]")]
    Shape { instruction: String, shape: Vec<usize>, text_len: usize },
}

/// What an embedding is stored under: the encoder's [`TextEncoder::id`] and the instruction
/// string exactly as given (the cleaning happens inside the tokenizer).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct CacheKey {
    pub encoder: String,
    pub instruction: String,
}

/// A tokenizer and an encoder with a map from instruction to embedding
/// `[1, text_len, dim]`: the first [`embed`](Self::embed) of an instruction tokenizes and
/// encodes it, every later one returns the stored tensor (a cheap shared handle).
/// Precomputed embeddings (e.g. Cosmos Policy's `libero_t5_embeddings.pkl`) can be
/// [`insert`](Self::insert)ed, so a known instruction never needs the encoder.
pub struct InstructionCache<E> {
    tokenizer: TextTokenizer,
    encoder: E,
    entries: HashMap<CacheKey, Tensor>,
}

impl<E: TextEncoder> InstructionCache<E> {
    pub fn new(tokenizer: TextTokenizer, encoder: E) -> Self {
        Self { tokenizer, encoder, entries: HashMap::new() }
    }

    pub fn encoder(&self) -> &E {
        &self.encoder
    }

    pub fn tokenizer(&self) -> &TextTokenizer {
        &self.tokenizer
    }

    fn key(&self, instruction: &str) -> CacheKey {
        CacheKey { encoder: self.encoder.id().to_string(), instruction: instruction.to_string() }
    }

    /// The embedding of `instruction`, encoded on the first call only.
    pub fn embed(&mut self, instruction: &str) -> Result<Tensor, CacheError> {
        let key = self.key(instruction);
        if let Some(hit) = self.entries.get(&key) {
            return Ok(hit.clone());
        }
        let tokens = self.tokenizer.encode(instruction)?;
        let embedding = self.encoder.encode(&tokens).map_err(|source| CacheError::Encode {
            encoder: key.encoder.clone(),
            instruction: instruction.to_string(),
            source: Box::new(source),
        })?;
        self.entries.insert(key, embedding.clone());
        Ok(embedding)
    }

    /// Stores a precomputed `[1, text_len, dim]` embedding of `instruction` (replacing and
    /// returning an earlier one).
    pub fn insert(&mut self, instruction: &str, embedding: Tensor) -> Result<Option<Tensor>, CacheError> {
        let text_len = self.tokenizer.text_len();
        if !matches!(embedding.dims(), [1, n, _] if *n == text_len) {
            return Err(CacheError::Shape {
                instruction: instruction.to_string(),
                shape: embedding.dims().to_vec(),
                text_len,
            });
        }
        Ok(self.entries.insert(self.key(instruction), embedding))
    }

    pub fn contains(&self, instruction: &str) -> bool {
        self.entries.contains_key(&self.key(instruction))
    }

    /// Number of stored embeddings.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Forgets every stored embedding.
    pub fn clear(&mut self) {
        self.entries.clear();
    }
}
