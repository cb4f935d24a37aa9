//! [`TextTokenizer`]: a `tokenizer.json` (the `tokenizers` crate) with the official text
//! cleaning, `</s>` and the truncation / padding to the model's text length.
//!
//! The official calls (Wan `HuggingfaceTokenizer(seq_len, clean='whitespace')` for umT5; Cosmos's
//! `batch_encode_plus(truncation=True, padding="max_length", max_length=512)` for T5) both tokenize
//! with `add_special_tokens=True`, which for T5 tokenizers appends `</s>`; truncation keeps the
//! `</s>` last. Here that is done explicitly, independent of the file's post-processor and
//! stored truncation / padding (both are switched off): content ids truncated to
//! `text_len − 1`, then `</s>`, then `<pad>` up to `text_len`.

use std::path::{Path, PathBuf};

use wamachine_core::checkpoint::{resolve, CheckpointError};

/// Why a tokenizer could not be loaded or a text not tokenized.
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error(transparent)]
    Resolve(#[from] CheckpointError),
    #[error("tokenizer {}: {reason}", path.display())]
    Load { path: PathBuf, reason: String },
    #[error("tokenizer {}: no `{token}` token in the vocabulary", path.display())]
    MissingToken { path: PathBuf, token: &'static str },
    #[error("text length {0}: need room for at least `</s>`")]
    TextLen(usize),
    #[error("tokenizing {text:?}: {reason}")]
    Encode { text: String, reason: String },
}

/// Text cleaning before tokenization.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clean {
    /// The text as given (Cosmos's T5).
    None,
    /// Wan's `clean='whitespace'`: `whitespace_clean(basic_clean(text))`, i.e. every run of
    /// whitespace (Python's `\s`) becomes one space, and the ends are stripped. `basic_clean`'s
    /// `ftfy.fix_text` and double `html.unescape` are not reproduced: they are the identity on
    /// task strings (ASCII without `&` entities, no mojibake), which is what the models get.
    Whitespace,
}

impl Clean {
    pub fn apply(self, text: &str) -> String {
        match self {
            Clean::None => text.to_string(),
            Clean::Whitespace => text.split(is_py_space).filter(|w| !w.is_empty()).collect::<Vec<_>>().join(" "),
        }
    }
}

/// Python's `str.isspace` (what `\s` matches in a `str` pattern): Unicode `White_Space` plus the
/// information separators U+001C..U+001F.
fn is_py_space(c: char) -> bool {
    c.is_whitespace() || ('\u{1c}'..='\u{1f}').contains(&c)
}

/// Text length and cleaning of one model's tokenizer call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TokenizerConfig {
    /// Tokens per prompt after truncation / padding (`</s>` included).
    pub text_len: usize,
    pub clean: Clean,
}

impl TokenizerConfig {
    /// Fast-WAM: umT5 (`google/umt5-xxl`), 128 tokens, Wan's whitespace cleaning.
    pub fn fastwam() -> Self {
        Self { text_len: 128, clean: Clean::Whitespace }
    }

    /// Motus: umT5 (`google/umt5-xxl`), 512 tokens, Wan's whitespace cleaning.
    pub fn motus() -> Self {
        Self { text_len: 512, clean: Clean::Whitespace }
    }

    /// Cosmos Policy: T5 (`google-t5/t5-11b`), 512 tokens, no cleaning.
    pub fn cosmos() -> Self {
        Self { text_len: 512, clean: Clean::None }
    }
}

/// Token ids of one prompt, padded to the text length, with the number of real tokens
/// (the content and its `</s>`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tokens {
    ids: Vec<u32>,
    len: usize,
}

impl Tokens {
    /// `ids` padded to the text length, the first `len` of them real.
    ///
    /// # Panics
    /// If `len` is 0 or exceeds `ids.len()`.
    pub fn new(ids: Vec<u32>, len: usize) -> Self {
        assert!(len >= 1 && len <= ids.len(), "{len} real tokens of {}", ids.len());
        Self { ids, len }
    }

    /// All `text_len` ids (`input_ids`).
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    /// The real tokens (`input_ids[:seq_len]`), `</s>` last unless a caller built them otherwise.
    pub fn real_ids(&self) -> &[u32] {
        &self.ids[..self.len]
    }

    /// Number of real tokens (`seq_len = mask.sum()`).
    pub fn real_len(&self) -> usize {
        self.len
    }

    pub fn text_len(&self) -> usize {
        self.ids.len()
    }

    /// `attention_mask`: 1 on the real tokens, 0 on padding.
    pub fn mask(&self) -> Vec<u32> {
        (0..self.ids.len()).map(|i| u32::from(i < self.len)).collect()
    }
}

/// A `tokenizer.json` tokenizer with a model's text length and cleaning.
#[derive(Clone, Debug)]
pub struct TextTokenizer {
    inner: tokenizers::Tokenizer,
    cfg: TokenizerConfig,
    eos: u32,
    pad: u32,
}

impl TextTokenizer {
    /// Loads `tokenizer.json` (e.g. `google/umt5-xxl`'s, or google-t5/t5-11b's); it must have
    /// `</s>` and `<pad>` tokens.
    pub fn from_file(path: impl AsRef<Path>, cfg: TokenizerConfig) -> Result<Self, TokenizerError> {
        let path = path.as_ref();
        let inner = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| TokenizerError::Load { path: path.to_path_buf(), reason: e.to_string() })?;
        Self::new(inner, cfg, path)
    }

    /// [`from_file`](Self::from_file) of the text of a `tokenizer.json` (e.g. one embedded in the
    /// binary); `source` names it in errors.
    pub fn from_json(json: &str, cfg: TokenizerConfig, source: &str) -> Result<Self, TokenizerError> {
        let path = Path::new(source);
        let inner = json
            .parse::<tokenizers::Tokenizer>()
            .map_err(|e| TokenizerError::Load { path: path.to_path_buf(), reason: e.to_string() })?;
        Self::new(inner, cfg, path)
    }

    fn new(mut inner: tokenizers::Tokenizer, cfg: TokenizerConfig, path: &Path) -> Result<Self, TokenizerError> {
        if cfg.text_len == 0 {
            return Err(TokenizerError::TextLen(0));
        }
        // the file's own truncation / padding would change `encode`'s ids: done here instead
        inner
            .with_truncation(None)
            .map_err(|e| TokenizerError::Load { path: path.to_path_buf(), reason: e.to_string() })?;
        inner.with_padding(None);
        let id = |token: &'static str| {
            inner.token_to_id(token).ok_or(TokenizerError::MissingToken { path: path.to_path_buf(), token })
        };
        let (eos, pad) = (id("</s>")?, id("<pad>")?);
        Ok(Self { inner, cfg, eos, pad })
    }

    /// [`from_file`](Self::from_file) of a spec resolved by [`resolve`]: a path, or
    /// `owner/name:file` in the local Hugging Face cache (e.g.
    /// `Wan-AI/Wan2.1-T2V-1.3B:google/umt5-xxl/tokenizer.json`). Never downloads.
    pub fn from_spec(spec: &str, cfg: TokenizerConfig) -> Result<Self, TokenizerError> {
        Self::from_file(resolve(spec)?, cfg)
    }

    pub fn config(&self) -> TokenizerConfig {
        self.cfg
    }

    pub fn text_len(&self) -> usize {
        self.cfg.text_len
    }

    pub fn eos_id(&self) -> u32 {
        self.eos
    }

    pub fn pad_id(&self) -> u32 {
        self.pad
    }

    /// Cleans `text`, tokenizes it without special tokens, truncates the content to
    /// `text_len − 1` ids, appends `</s>` and pads with `<pad>` to `text_len`.
    pub fn encode(&self, text: &str) -> Result<Tokens, TokenizerError> {
        let cleaned = self.cfg.clean.apply(text);
        let encoding = self
            .inner
            .encode(cleaned.as_str(), false)
            .map_err(|e| TokenizerError::Encode { text: text.to_string(), reason: e.to_string() })?;
        let mut ids = encoding.get_ids().to_vec();
        ids.truncate(self.cfg.text_len - 1);
        ids.push(self.eos);
        let len = ids.len();
        ids.resize(self.cfg.text_len, self.pad);
        Ok(Tokens::new(ids, len))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn whitespace_clean_is_wans() {
        let c = Clean::Whitespace;
        assert_eq!(c.apply("  pick up\tthe \n\n black bowl  "), "pick up the black bowl");
        assert_eq!(c.apply("a\u{a0}b\u{3000}c\u{1f}d"), "a b c d");
        assert_eq!(c.apply(" \t "), "");
        assert_eq!(Clean::None.apply("  a  b "), "  a  b ");
    }

    #[test]
    fn tokens_mask_and_real_ids() {
        let t = Tokens::new(vec![5, 6, 1, 0, 0], 3);
        assert_eq!((t.real_ids(), t.real_len(), t.text_len()), (&[5, 6, 1][..], 3, 5));
        assert_eq!(t.mask(), vec![1, 1, 1, 0, 0]);
    }
}
