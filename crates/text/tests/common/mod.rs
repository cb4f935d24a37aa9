//! A tiny T5-style `tokenizer.json` (SentencePiece unigram, Metaspace, `$A </s>` post-processor),
//! written on the fly; the real umT5 / T5 files cannot be downloaded in tests.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

/// Pieces after `<pad>` 0, `</s>` 1, `<unk>` 2: `▁pick` 3, `▁up` 4, `▁the` 5, `▁black` 6,
/// `▁bowl` 7, `▁` 8, then single letters.
pub const PIECES: [&str; 5] = ["▁pick", "▁up", "▁the", "▁black", "▁bowl"];

fn special(id: u32, content: &str) -> Value {
    json!({"id": id, "content": content, "single_word": false, "lstrip": false, "rstrip": false,
           "normalized": false, "special": true})
}

/// The tokenizer JSON; `with_eos = false` leaves `</s>` out of the vocabulary. The file's own
/// truncation (4) and padding (6) are set on purpose: the wrapper must ignore them.
pub fn tokenizer_json(with_eos: bool) -> Value {
    let mut vocab =
        vec![json!(["<pad>", 0.0]), json!([if with_eos { "</s>" } else { "<s>" }, 0.0]), json!(["<unk>", 0.0])];
    vocab.extend(PIECES.iter().map(|p| json!([p, -2.0])));
    vocab.push(json!(["▁", -4.0]));
    vocab.extend("abcdefghijklmnopqrstuvwxyz".chars().map(|c| json!([c.to_string(), -6.0])));
    let metaspace = json!({"type": "Metaspace", "replacement": "▁", "prepend_scheme": "always", "split": true});
    let eos = if with_eos { "</s>" } else { "<s>" };
    json!({
        "version": "1.0",
        "truncation": {"direction": "Right", "max_length": 4, "strategy": "LongestFirst", "stride": 0},
        "padding": {"strategy": {"Fixed": 6}, "direction": "Right", "pad_to_multiple_of": null, "pad_id": 0,
                    "pad_type_id": 0, "pad_token": "<pad>"},
        "added_tokens": [special(0, "<pad>"), special(1, eos), special(2, "<unk>")],
        "normalizer": null,
        "pre_tokenizer": metaspace,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": eos, "type_id": 0}}],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": eos, "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 0}}, {"SpecialToken": {"id": eos, "type_id": 0}}],
            "special_tokens": {eos: {"id": eos, "ids": [1], "tokens": [eos]}}
        },
        "decoder": metaspace,
        "model": {"type": "Unigram", "unk_id": 2, "vocab": vocab, "byte_fallback": false}
    })
}

/// Writes [`tokenizer_json`] into `dir` and returns the path.
pub fn write_tokenizer(dir: &Path, with_eos: bool) -> PathBuf {
    let path = dir.join("tokenizer.json");
    std::fs::write(&path, serde_json::to_string_pretty(&tokenizer_json(with_eos)).unwrap()).unwrap();
    path
}
