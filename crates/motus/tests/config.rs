//! The full-size config of models/motus.toml and configs built from golden config.json files.

mod common;

use wamachine_motus::{Config, ConfigError};

const MODEL_FILE: &str = include_str!("../../../models/motus.toml");

#[test]
fn model_file_is_the_full_size_config() {
    assert_eq!(Config::from_model_file(MODEL_FILE).unwrap(), Config::robotwin2());
    // validation errors name the bad field
    let bad = MODEL_FILE.replace("num_heads = 24", "num_heads = 25");
    match Config::from_model_file(&bad) {
        Err(ConfigError::Invalid { field, .. }) => assert_eq!(field, "video.num_heads"),
        other => panic!("{other:?}"),
    }
    let unknown = MODEL_FILE.replace("num_registers = 4", "registers = 4");
    let err = Config::from_model_file(&unknown).unwrap_err().to_string();
    assert!(err.contains("registers"), "{err}");
}

#[test]
fn golden_config_json() {
    let cfg = common::golden_config();
    let v = &cfg.video;
    assert_eq!((v.dim, v.ffn_dim, v.num_heads, v.num_layers, v.in_dim, v.out_dim), (64, 128, 4, 4, 8, 8));
    assert_eq!((v.patch_size, v.freq_dim, v.text_dim, v.text_len, v.eps), ([1, 2, 2], 256, 32, 16, 1e-6));
    let a = &cfg.action;
    assert_eq!(
        (a.dim, a.ffn_dim, a.num_layers, a.state_dim, a.action_dim, a.num_actions, a.num_registers, a.eps),
        (32, 128, 4, 14, 14, 16, 4, 1e-6)
    );
    assert_eq!(a.pos_len(), 22);
    let u = &cfg.und;
    assert_eq!((u.dim, u.ffn_dim, u.num_layers, u.vlm_dim, u.eps), (16, 64, 4, 48, 1e-5));
    assert_eq!(
        (cfg.vlm.text.hidden_size, cfg.vlm.vision.depth, cfg.vlm.vision.deepstack_visual_indexes.clone()),
        (48, 3, vec![0, 1])
    );
    // serde round trip through TOML, as a model file would hold it
    let mut file = toml::Table::new();
    file.insert("model".into(), toml::Value::try_from(&cfg).unwrap());
    assert_eq!(Config::from_model_file(&toml::to_string(&file).unwrap()).unwrap(), cfg);
}
