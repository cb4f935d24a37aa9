//! The prompt path without downloads: a tiny byte-level BPE `tokenizer.json` built here, the
//! Motus chat layout, the special-token check and the local Hugging Face cache lookup.

use candle_core::{DType, Device};
use wamachine_qwen3vl::{Config, ImageProcessor, Processor, ProcessorError, RgbImage};

/// Byte-level BPE over `user`, `hi`, `\n` (Ċ) and the five chat/vision specials (ids 11..15:
/// `tokenizers` numbers added tokens after the model vocabulary, as in the real file).
fn tokenizer_json() -> String {
    let special = |id: u32, s: &str| {
        format!(
            r#"{{"id":{id},"content":"{s}","single_word":false,"lstrip":false,"rstrip":false,"normalized":false,"special":true}}"#
        )
    };
    let added = [
        special(11, "<|im_start|>"),
        special(12, "<|im_end|>"),
        special(13, "<|vision_start|>"),
        special(14, "<|vision_end|>"),
        special(15, "<|image_pad|>"),
    ]
    .join(",");
    format!(
        r#"{{"version":"1.0","truncation":null,"padding":null,"added_tokens":[{added}],"normalizer":null,
        "pre_tokenizer":{{"type":"ByteLevel","add_prefix_space":false,"trim_offsets":true,"use_regex":true}},
        "post_processor":null,"decoder":{{"type":"ByteLevel","add_prefix_space":true,"trim_offsets":true,"use_regex":true}},
        "model":{{"type":"BPE","dropout":null,"unk_token":null,"continuing_subword_prefix":null,"end_of_word_suffix":null,
        "fuse_unk":false,"byte_fallback":false,"ignore_merges":false,
        "vocab":{{"u":0,"s":1,"e":2,"r":3,"Ċ":4,"h":5,"i":6,"us":7,"er":8,"user":9,"hi":10}},
        "merges":["u s","e r","us er","h i"]}}}}"#
    )
}

fn config() -> Config {
    let mut cfg = Config::qwen3_vl_2b();
    (cfg.image_token_id, cfg.video_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id) = (15, 16, 13, 14);
    cfg.vision.patch_size = 2;
    cfg
}

fn write(dir: &std::path::Path, json: &str) -> std::path::PathBuf {
    let path = dir.join("tokenizer.json");
    std::fs::write(&path, json).unwrap();
    path
}

#[test]
fn motus_prompt_ids_pixels_and_cache_lookup() {
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), &tokenizer_json());
    let image = ImageProcessor { do_resize: false, ..ImageProcessor::for_config(&config()) };
    let p = Processor::from_file(&path, image.clone(), &config()).unwrap();
    // 8×12 image, patch 2, merge 2 → grid (1, 4, 6) → 6 image tokens
    let img = RgbImage::new(8, 12, (0..8 * 12 * 3).map(|i| (i % 251) as u8).collect()).unwrap();
    let inputs = p.motus_prompt("hi", &img, &Device::Cpu).unwrap();
    let ids = inputs.input_ids.to_vec2::<u32>().unwrap();
    let want: Vec<u32> = [11, 9, 4, 10, 13].into_iter().chain([15; 6]).chain([14, 12, 4]).collect();
    assert_eq!(ids, vec![want]);
    assert_eq!(
        inputs.attention_mask.unwrap().to_dtype(DType::F32).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(),
        14.0
    );
    assert_eq!(inputs.pixel_values.unwrap().dims(), &[24, 3 * 2 * 2 * 2]);
    assert_eq!(inputs.image_grid_thw[0].tokens(2), 6);

    // a config whose image token is not the tokenizer's image pad is refused
    let mut other = config();
    other.image_token_id = 99;
    match Processor::from_file(&path, image.clone(), &other) {
        Err(ProcessorError::SpecialToken { token, found, expected: 99 }) => {
            assert_eq!((token.as_str(), found.as_str()), ("<|image_pad|>", "id 15"))
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("accepted a mismatched tokenizer"),
    }

    // `owner/name` in the local HF cache: models--owner--name/{refs/main, snapshots/<rev>/tokenizer.json}
    let cache = tempfile::tempdir().unwrap();
    let repo = cache.path().join("models--Qwen--Tiny-VL");
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), "abc123").unwrap();
    let snap = repo.join("snapshots/abc123");
    std::fs::create_dir_all(&snap).unwrap();
    write(&snap, &tokenizer_json());
    // the only test of this binary that touches the environment
    std::env::set_var("HF_HUB_CACHE", cache.path());
    let cached = Processor::from_hf_cache("Qwen/Tiny-VL", image, &config()).unwrap();
    assert_eq!(cached.encode("user").unwrap(), vec![9]);
    assert!(matches!(
        Processor::from_hf_cache("Qwen/Missing", ImageProcessor::qwen3_vl(), &config()),
        Err(ProcessorError::Checkpoint(_))
    ));
}
