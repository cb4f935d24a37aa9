//! `TextTokenizer` on a tiny T5-style `tokenizer.json` built on the fly.

mod common;

use wamachine_text::{Clean, TextTokenizer, TokenizerConfig, TokenizerError};

fn tokenizer(text_len: usize, clean: Clean) -> (tempfile::TempDir, TextTokenizer) {
    let dir = tempfile::tempdir().unwrap();
    let path = common::write_tokenizer(dir.path(), true);
    let tok = TextTokenizer::from_file(&path, TokenizerConfig { text_len, clean }).unwrap();
    (dir, tok)
}

#[test]
fn eos_once_then_pad_to_the_text_length() {
    let (_dir, tok) = tokenizer(10, Clean::Whitespace);
    assert_eq!((tok.eos_id(), tok.pad_id(), tok.text_len()), (1, 0, 10));
    let t = tok.encode("pick up the black bowl").unwrap();
    // the file's post-processor would add `</s>` too, and its truncation (4) / padding (6)
    // would cut or pad: neither applies
    assert_eq!(t.ids(), &[3, 4, 5, 6, 7, 1, 0, 0, 0, 0]);
    assert_eq!((t.real_len(), t.text_len()), (6, 10));
    assert_eq!(t.mask(), vec![1, 1, 1, 1, 1, 1, 0, 0, 0, 0]);
    // letters for an unknown word, still one `</s>`
    let t = tok.encode("pick ab").unwrap();
    assert_eq!(t.real_ids(), &[3, 8, 9, 10, 1]);
}

#[test]
fn truncation_keeps_eos_last() {
    let (_dir, tok) = tokenizer(3, Clean::Whitespace);
    let t = tok.encode("pick up the black bowl").unwrap();
    assert_eq!((t.ids(), t.real_len()), (&[3, 4, 1][..], 3));
    let (_dir, tok) = tokenizer(6, Clean::Whitespace);
    // exactly full: 5 pieces + `</s>`, no padding
    assert_eq!(tok.encode("pick up the black bowl").unwrap().ids(), &[3, 4, 5, 6, 7, 1]);
    let (_dir, tok) = tokenizer(1, Clean::Whitespace);
    assert_eq!(tok.encode("pick").unwrap().ids(), &[1]);
}

/// Wan's whitespace cleaning makes runs of whitespace irrelevant; without it (Cosmos's T5 call)
/// they reach the Metaspace pre-tokenizer as extra `▁` pieces.
#[test]
fn whitespace_cleaning() {
    let messy = "  pick\tup \n the   black bowl ";
    let (_dir, wan) = tokenizer(12, Clean::Whitespace);
    assert_eq!(wan.encode(messy).unwrap(), wan.encode("pick up the black bowl").unwrap());
    let (_dir, raw) = tokenizer(12, Clean::None);
    let t = raw.encode(messy).unwrap();
    assert!(t.real_ids().contains(&8), "{:?}", t.real_ids());
    assert_eq!(raw.config(), TokenizerConfig { text_len: 12, clean: Clean::None });
}

#[test]
fn model_configs() {
    assert_eq!(TokenizerConfig::fastwam(), TokenizerConfig { text_len: 128, clean: Clean::Whitespace });
    assert_eq!(TokenizerConfig::motus(), TokenizerConfig { text_len: 512, clean: Clean::Whitespace });
    assert_eq!(TokenizerConfig::cosmos(), TokenizerConfig { text_len: 512, clean: Clean::None });
}

#[test]
fn load_errors_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let path = common::write_tokenizer(dir.path(), false);
    let err = TextTokenizer::from_file(&path, TokenizerConfig::fastwam()).unwrap_err();
    assert!(matches!(err, TokenizerError::MissingToken { token: "</s>", .. }), "{err}");
    assert!(err.to_string().contains("no `</s>` token"), "{err}");
    let path = common::write_tokenizer(dir.path(), true);
    let err = TextTokenizer::from_file(&path, TokenizerConfig { text_len: 0, clean: Clean::None }).unwrap_err();
    assert!(matches!(err, TokenizerError::TextLen(0)));
    std::fs::write(&path, "{\"version\": \"1.0\"}").unwrap();
    let err = TextTokenizer::from_file(&path, TokenizerConfig::fastwam()).unwrap_err();
    assert!(matches!(err, TokenizerError::Load { .. }) && err.to_string().contains("tokenizer.json"), "{err}");
}

/// A spec is a path or `owner/name:file` in the local Hugging Face cache; nothing is downloaded.
#[test]
fn from_spec_resolves_paths_and_never_downloads() {
    let dir = tempfile::tempdir().unwrap();
    let path = common::write_tokenizer(dir.path(), true);
    let tok = TextTokenizer::from_spec(path.to_str().unwrap(), TokenizerConfig::fastwam()).unwrap();
    assert_eq!(tok.encode("pick").unwrap().real_ids(), &[3, 1]);
    let err = TextTokenizer::from_spec(
        "no-such-owner/no-such-repo:google/umt5-xxl/tokenizer.json",
        TokenizerConfig::fastwam(),
    )
    .unwrap_err();
    assert!(matches!(err, TokenizerError::Resolve(_)), "{err}");
}
