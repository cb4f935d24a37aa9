//! Config constructors: full size, model file, golden `config.json` (shipped and other small
//! configs), and validation errors that name the field.

mod common;

use common::{golden_json, other_golden_json};
use serde_json::{json, Value};
use wamachine_core::json::JsonError;
use wamachine_cosmos::{Config, ConfigError, Layout, RopeBuffers};

const MODEL_FILE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/cosmos.toml");

fn field(e: ConfigError) -> String {
    match e {
        ConfigError::Invalid { field, .. } | ConfigError::Missing { field } => field,
        ConfigError::Json(JsonError { path, .. }) => path,
        ConfigError::File { path, reason } => panic!("file error {path}: {reason}"),
    }
}

#[test]
fn model_file_is_the_full_size_config() {
    assert_eq!(Config::from_model_file(MODEL_FILE).unwrap(), Config::libero_2b());
}

#[test]
fn serde_roundtrips() {
    let cfg = Config::libero_2b();
    let text = toml::to_string(&toml::toml! { id = "cosmos" }).unwrap()
        + "[model]\n"
        + &toml::to_string(&cfg).unwrap().replace("[layout]", "[model.layout]").replace("[sampler]", "[model.sampler]");
    assert_eq!(Config::from_toml_str(&text).unwrap(), cfg);
    let back: Config = serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
    assert_eq!(back, cfg);
}

#[test]
fn model_file_errors_name_the_field() {
    let text = std::fs::read_to_string(MODEL_FILE).unwrap();
    assert_eq!(
        field(Config::from_toml_str(&text.replace("num_heads = 16", "num_heads = 3")).unwrap_err()),
        "num_heads"
    );
    assert_eq!(
        field(Config::from_toml_str(&text.replace("action_frame = 4", "action_frame = 3")).unwrap_err()),
        "layout.action_frame"
    );
    let unknown =
        Config::from_toml_str(&text.replace("mlp_ratio = 4.0", "mlp_ratio = 4.0\nqk_norm = true")).unwrap_err();
    assert!(unknown.to_string().contains("qk_norm"), "{unknown}");
    assert_eq!(field(Config::from_toml_str("id = \"cosmos\"").unwrap_err()), "model");
}

#[test]
fn shipped_golden_config() {
    let cfg = Config::from_golden_json(&golden_json()).unwrap();
    assert_eq!(
        (
            cfg.model_channels,
            cfg.num_blocks,
            cfg.num_heads,
            cfg.head_dim(),
            cfg.adaln_lora_dim,
            cfg.crossattn_emb_channels
        ),
        (128, 4, 4, 32, 32, 64)
    );
    assert_eq!(cfg.rope_buffers, RopeBuffers::F32);
    let rope = cfg.rope_split();
    assert_eq!((rope.dim_t, rope.dim_h, rope.dim_w), (12, 10, 10));
    let want = Layout {
        latent_frames: 3,
        latent_height: 8,
        latent_width: 8,
        conditioning_frames: 2,
        proprio_frame: Some(1),
        wrist_frame: None,
        primary_frame: None,
        action_frame: 2,
        future_proprio_frame: None,
        future_wrist_frame: None,
        future_primary_frame: None,
        value_frame: Some(2),
        action_chunk: 4,
        action_dim: 7,
        proprio_dim: 9,
    };
    assert_eq!(cfg.layout, want);
    assert_eq!((cfg.sampler.num_stages, cfg.sampler.noise_seed), (5, 195));
}

#[test]
fn other_small_golden_config() {
    let cfg = Config::from_golden_json(&other_golden_json()).unwrap();
    assert_eq!((cfg.head_dim(), cfg.mlp_hidden(), cfg.num_blocks), (40, 240, 6));
    assert_eq!(cfg.layout.grid(&cfg), (4, 3, 5));
    let rope = cfg.rope_split();
    assert_eq!((rope.dim_t, rope.dim_h, rope.dim_w), (16, 12, 12));
    assert_ne!(rope.theta_h, rope.theta_w);
    assert_eq!(
        (cfg.layout.action_frame, cfg.layout.value_frame, cfg.layout.action_chunk, cfg.layout.action_dim),
        (3, Some(3), 3, 5)
    );
}

#[test]
fn golden_json_errors_name_the_field() {
    let bad = |edit: &dyn Fn(&mut Value)| {
        let mut j = golden_json();
        edit(&mut j);
        field(Config::from_golden_json(&j).unwrap_err())
    };
    assert_eq!(bad(&|j| j["derived"]["rope"]["dim_h"] = json!(12)), "derived.rope.dim_h");
    assert_eq!(bad(&|j| j["derived"]["rope"]["theta_h"] = json!(39482.3)), "derived.rope.theta_h");
    assert_eq!(bad(&|j| j["constructor_kwargs"]["qkv_bias"] = json!(true)), "constructor_kwargs.qkv_bias");
    assert_eq!(
        bad(&|j| j["constructor_kwargs"]["concat_padding_mask"] = json!(false)),
        "constructor_kwargs.concat_padding_mask"
    );
    assert_eq!(bad(&|j| j["constructor_kwargs"]["pos_emb_cls"] = json!("sincos")), "constructor_kwargs.pos_emb_cls");
    assert_eq!(bad(&|j| j["constructor_kwargs"]["num_heads"] = json!(5)), "num_heads");
    assert_eq!(
        bad(&|j| j["constructor_kwargs"].as_object_mut().unwrap().remove("model_channels").map(drop).unwrap()),
        "constructor_kwargs.model_channels"
    );
    assert_eq!(bad(&|j| j["denoiser"]["scaling"] = json!("edm")), "denoiser.scaling");
    assert_eq!(bad(&|j| j["sampler"]["sigmas"][2] = json!(20.9724487)), "sampler.sigmas");
    assert_eq!(bad(&|j| j["readout"]["frame"] = json!(1)), "layout.action_frame");
    assert_eq!(bad(&|j| j["derived"]["latent_shape_CTHW"] = json!([16, 3, 7, 8])), "layout.latent_height");
}
