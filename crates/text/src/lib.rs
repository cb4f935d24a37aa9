//! wamachine-text: the text encoders of the World Action Models, in pure candle (spec
//! `docs/specs/encoders.md`).
//!
//! - [`Umt5Encoder`] (Fast-WAM, Motus): Wan's umT5-XXL encoder in our own code — Wan's key
//!   names, a relative-position bias per layer, bidirectional buckets, the padding mask, no
//!   attention scaling, gated tanh-GELU FFN, T5 RMSNorm in f32. [`Config::umt5_xxl`],
//!   [`Config::from_golden_json`]; [`Umt5Encoder::load`] reads `models_t5_umt5-xxl-enc-bf16.pth`
//!   (or DiffSynth's `.safetensors`) strictly.
//! - [`T5Encoder`] (Cosmos Policy): candle-transformers' `t5` encoder ([`t5_11b`]) on the real
//!   tokens, zero-padded to 512 rows.
//! - [`TextTokenizer`]: a `tokenizer.json` with Wan's whitespace cleaning, `</s>`, truncation and
//!   padding to the model's length ([`TokenizerConfig::fastwam`] 128, [`TokenizerConfig::motus`]
//!   512, [`TokenizerConfig::cosmos`] 512).
//! - [`TextEncoder`] and [`InstructionCache`]: each instruction encoded once, reused across
//!   replans and episodes.
//! - [`verify()`]: the golden rows of `tests/golden/umt5` (Wan-format files).
//!
//! Output layout of both encoders: `[1, text_len, dim]`, the real tokens' rows (`</s>`
//! included) followed by zero rows, in the model's dtype.
mod cache;
mod config;
mod encoder;
mod t5;
mod tokenizer;
mod umt5;
mod verify;

pub use cache::{CacheError, CacheKey, InstructionCache};
pub use config::{Config, ConfigError};
pub use encoder::{zero_pad_rows, TextEncoder};
pub use t5::{t5_11b, t5_config_from_json, T5Encoder};
pub use tokenizer::{Clean, TextTokenizer, TokenizerConfig, TokenizerError, Tokens};
pub use umt5::{
    key_mask, relative_position_bucket, relative_position_buckets, Attention, Block, FeedForward, LoadError,
    RelativeBias, Umt5Encoder,
};
pub use verify::{load_golden, verify, verify_on};
