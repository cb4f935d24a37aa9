//! Shared by the integration tests: the golden folder and golden-format configs.

use serde_json::{json, Value};

pub const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/cosmos");

/// The shipped golden `config.json`.
pub fn golden_json() -> Value {
    serde_json::from_str(&std::fs::read_to_string(format!("{GOLDEN}/config.json")).unwrap()).unwrap()
}

/// Another small config in the golden format: 6 blocks, 3 heads of 40 (RoPE 16/12/12),
/// non-square latent 4×6×10, its own derived values.
pub fn other_golden_json() -> Value {
    let mut j = golden_json();
    let kw = &mut j["constructor_kwargs"];
    kw["model_channels"] = json!(120);
    kw["num_heads"] = json!(3);
    kw["num_blocks"] = json!(6);
    kw["adaln_lora_dim"] = json!(8);
    kw["crossattn_emb_channels"] = json!(24);
    kw["mlp_ratio"] = json!(2.0);
    kw["rope_h_extrapolation_ratio"] = json!(2.0);
    let d = &mut j["derived"];
    d["head_dim"] = json!(40);
    d["mlp_hidden"] = json!(240);
    d["latent_shape_CTHW"] = json!([16, 4, 6, 10]);
    d["patch_grid_THW"] = json!([4, 3, 5]);
    d["num_tokens"] = json!(60);
    d["timestep_sinusoid_half"] = json!(60);
    d["rope"] = json!({"dim_t": 16, "dim_h": 12, "dim_w": 12, "n_freq_t": 8, "n_freq_h": 6, "n_freq_w": 6,
        "theta_t": 10000.0, "theta_h": 10000.0 * 2f64.powf(1.2), "theta_w": 10000.0 * 3f64.powf(1.2), "fps_modulation": false});
    j["denoiser_test"]["num_conditional_frames"] = json!(2);
    j["readout"] = json!({"action_chunk_shape": [3, 5], "frame": 3});
    j
}
