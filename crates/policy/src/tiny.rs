//! The three policies end to end with seeded random weights ([`RandomBackend`]), no files:
//! at [`Size::Tiny`] for CPU tests and demos, at [`Size::Full`] (the released architectures:
//! Cosmos-Predict2-2B + Wan2.1 VAE + T5-11B; Fast-WAM 6B + Wan2.2 VAE + umT5-XXL; Motus 8B +
//! Wan2.2 VAE + umT5-XXL + Qwen3-VL-2B) for GPU timing of the O2A breakdown — one code path,
//! only the configs differ.
//!
//! Tiny: the golden architectures' widths (`tests/golden/*/config.json`, embedded), tiny VAEs
//! (the golden VAE widths with the DiT's latent channels), tiny T5 / umT5 / Qwen3-VL encoders.
//! Both sizes: word-level tokenizers (`fixtures/t5-tokenizer.json`; the Qwen one built in code
//! with the config's vision-token ids — real prompts map mostly to `<unk>`, which changes no
//! cost), synthetic dataset statistics, and the WAMachine profiles of `models/<id>.toml` fitted
//! to the depth (layer splits scaled, Fast-WAM's action shift 10 of 32 scaled to the horizon;
//! identity at full size).
//!
//! | model | DiT | latent | model image | raw cameras |
//! |---|---|---|---|---|
//! | cosmos | D128, 4 blocks | 16 × 9 × 4 × 4 | 32 × 32 (crop 30) | 2 × 40×40 |
//! | fastwam | video D64 / action D32, 4 + 4 | 16 × 3 × 4 × 8, 8 actions | 2 × 64×64 | 2 × 72×72 |
//! | motus | D64 / D32 / D16, 4 groups | 8 × 3 × 4 × 4, 16 actions | 64 × 64 | head 24×32, wrists 24×32 |

use candle_core::{DType, Device};
use serde_json::{json, Value};
use wamachine_core::checkpoint::RandomBackend;
use wamachine_cosmos::{CosmosDit, Denoiser, Layout};
use wamachine_fastwam::FastWam;
use wamachine_motus::Motus;
use wamachine_qwen3vl::{ImageProcessor, Processor, Qwen3VL};
use wamachine_stateful::{Mode, Profile};
use wamachine_text::{Clean, T5Encoder, TextTokenizer, TokenizerConfig, Umt5Encoder};
use wamachine_vae::WanVae;

use crate::cosmos::{self, CosmosKit};
use crate::error::{PolicyError, Result};
use crate::fastwam::{self, FastWamKit};
use crate::motus::{self, MotusKit};
use crate::policy::WamPolicy;
use crate::stats::DatasetStats;

const COSMOS_JSON: &str = include_str!("../../../tests/golden/cosmos/config.json");
const FASTWAM_JSON: &str = include_str!("../../../tests/golden/fastwam/config.json");
const MOTUS_JSON: &str = include_str!("../../../tests/golden/motus/config.json");
const VAE21_JSON: &str = include_str!("../../../tests/golden/vae21/config.json");
const VAE22_JSON: &str = include_str!("../../../tests/golden/vae22/config.json");
const COSMOS_TOML: &str = include_str!("../../../models/cosmos.toml");
const FASTWAM_TOML: &str = include_str!("../../../models/fastwam.toml");
const MOTUS_TOML: &str = include_str!("../../../models/motus.toml");
/// Word-level T5-style tokenizer (`<pad>` 0, `</s>` 1, `<unk>` 2) covering the prompt templates.
pub const T5_TOKENIZER: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/fixtures/t5-tokenizer.json");
const T5_TOKENIZER_JSON: &str = include_str!("../fixtures/t5-tokenizer.json");

/// Vocabulary of the tiny text encoders (≥ the tokenizer fixture's 74 ids).
const TINY_VOCAB: usize = 128;

/// Which configs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Size {
    /// The golden widths (seconds on a CPU).
    Tiny,
    /// The released architectures (billions of parameters: a GPU and bf16).
    Full,
}

/// What to build: size, device, dtype of every network, seed of the random weights.
#[derive(Clone, Debug)]
pub struct Build {
    pub size: Size,
    pub device: Device,
    pub dtype: DType,
    pub seed: u64,
}

impl Build {
    /// Tiny, CPU, f32.
    pub fn tiny(seed: u64) -> Self {
        Self { size: Size::Tiny, device: Device::Cpu, dtype: DType::F32, seed }
    }

    /// Full size on `device` in `dtype`.
    pub fn full(device: &Device, dtype: DType, seed: u64) -> Self {
        Self { size: Size::Full, device: device.clone(), dtype, seed }
    }

    fn vb(&self, salt: u64) -> candle_nn::VarBuilder<'static> {
        RandomBackend::new(self.seed.wrapping_mul(0x9e37_79b9).wrapping_add(salt)).var_builder(self.dtype, &self.device)
    }

    fn tiny_size(&self) -> bool {
        self.size == Size::Tiny
    }
}

fn json(text: &str) -> Value {
    serde_json::from_str(text).expect("embedded JSON is valid")
}

fn bad(what: &str, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Model(format!("{what}: {e}"))
}

/// The VAE: a golden config with `z_dim` latent channels (tables cut), or the released one.
fn vae(b: &Build, golden: &str, full: wamachine_vae::Config, z_dim: usize) -> Result<WanVae> {
    let cfg = if b.tiny_size() {
        let mut cfg = wamachine_vae::Config::from_golden_json(&json(golden)).map_err(|e| bad("tiny vae", e))?;
        cfg.z_dim = z_dim;
        cfg.latent_mean.truncate(z_dim);
        cfg.latent_std.truncate(z_dim);
        cfg
    } else {
        full
    };
    Ok(WanVae::new(&cfg, b.vb(11))?)
}

/// umT5: at width `dim` (2 layers, 4 heads) when tiny, Wan's umT5-XXL at full size.
fn umt5(b: &Build, dim: usize) -> Result<Umt5Encoder> {
    let cfg = if b.tiny_size() {
        wamachine_text::Config {
            vocab: TINY_VOCAB,
            dim,
            dim_attn: dim,
            dim_ffn: 2 * dim,
            num_heads: 4,
            num_layers: 2,
            num_buckets: 8,
            max_distance: 16,
            eps: 1e-6,
        }
    } else {
        wamachine_text::Config::umt5_xxl()
    };
    Ok(Umt5Encoder::new(&cfg, b.vb(12))?)
}

/// candle's T5 encoder: at width `dim` (2 layers, 4 heads, ReLU FFN) when tiny, T5-11B at full.
fn t5_encoder(b: &Build, dim: usize) -> Result<T5Encoder> {
    let mut cfg = wamachine_text::t5_11b();
    if b.tiny_size() {
        cfg.vocab_size = TINY_VOCAB;
        cfg.d_model = dim;
        cfg.d_kv = dim / 4;
        cfg.num_heads = 4;
        cfg.d_ff = 2 * dim;
        cfg.num_layers = 2;
        cfg.num_decoder_layers = Some(2);
        cfg.relative_attention_num_buckets = 8;
        cfg.relative_attention_max_distance = 16;
    }
    Ok(T5Encoder::new(&cfg, b.vb(13))?)
}

fn tokenizer(text_len: usize, clean: Clean) -> Result<TextTokenizer> {
    Ok(TextTokenizer::from_file(T5_TOKENIZER, TokenizerConfig { text_len, clean })?)
}

/// A word-level Qwen tokenizer over the fixture's words with the config's vision-token ids
/// (and `<|im_start|>` / `<|im_end|>` after them).
pub fn qwen_tokenizer(cfg: &wamachine_qwen3vl::Config) -> Result<tokenizers::Tokenizer> {
    let words = json(T5_TOKENIZER_JSON)["model"]["vocab"]
        .as_object()
        .map(|m| {
            let mut w: Vec<(&String, u64)> = m.iter().filter_map(|(k, v)| v.as_u64().map(|i| (k, i))).collect();
            w.sort_by_key(|(_, i)| *i);
            w.into_iter().map(|(k, _)| k.clone()).filter(|k| !k.starts_with('<')).collect::<Vec<_>>()
        })
        .unwrap_or_default();
    let top = cfg.image_token_id.max(cfg.video_token_id).max(cfg.vision_start_token_id).max(cfg.vision_end_token_id);
    let special = [
        ("<|vision_start|>", cfg.vision_start_token_id),
        ("<|vision_end|>", cfg.vision_end_token_id),
        ("<|image_pad|>", cfg.image_token_id),
        ("<|video_pad|>", cfg.video_token_id),
        ("<|im_start|>", top + 2),
        ("<|im_end|>", top + 3),
    ];
    let mut vocab = serde_json::Map::new();
    vocab.insert("<unk>".into(), json!(0));
    for (i, w) in words.iter().enumerate() {
        vocab.insert(w.clone(), json!(i + 1));
    }
    for (t, id) in special {
        vocab.insert(t.into(), json!(id));
    }
    let added: Vec<Value> = special
        .iter()
        .map(|(t, id)| {
            json!({"id": id, "content": t, "single_word": false, "lstrip": false, "rstrip": false,
                   "normalized": false, "special": true})
        })
        .collect();
    let spec = json!({"version": "1.0", "truncation": null, "padding": null, "added_tokens": added,
        "normalizer": null, "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null, "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"}});
    spec.to_string().parse::<tokenizers::Tokenizer>().map_err(|e| bad("qwen tokenizer", e))
}

/// `0 < q < s < e < L` scaled from the full-size split to `layers`.
fn scale_split(q: usize, s: usize, e: usize, l: usize, layers: usize) -> (usize, usize, usize) {
    let r = |x: usize| ((x * layers) as f64 / l as f64).round() as usize;
    let q2 = r(q).clamp(1, layers - 3);
    let s2 = r(s).clamp(q2 + 1, layers - 2);
    let e2 = r(e).clamp(s2 + 1, layers - 1);
    (q2, s2, e2)
}

/// The model file's profile with every branch's split scaled to `layers` and `extra` overrides.
fn profile(toml: &str, layers: usize, extra: &[String]) -> Result<Profile> {
    let mut p = Profile::from_model_toml(toml).map_err(|e| bad("profile", e))?;
    let mut sets: Vec<String> = p
        .branch
        .iter()
        .map(|b| {
            let sp = b.split;
            let (q, s, e) = scale_split(sp.q, sp.s, sp.e, sp.l, layers);
            format!("branch.{}.split={{ q = {q}, s = {s}, e = {e}, L = {layers} }}", b.name)
        })
        .collect();
    sets.extend(extra.iter().cloned());
    p.apply_overrides(sets.iter().map(String::as_str)).map_err(|e| bad("profile", e))?;
    Ok(p)
}

/// Synthetic LIBERO-style statistics: dimension i in `[−1 − 0.1 i, 1 + 0.2 i]`.
fn ranges(dims: usize) -> (Vec<f64>, Vec<f64>) {
    ((0..dims).map(|i| -1.0 - 0.1 * i as f64).collect(), (0..dims).map(|i| 1.0 + 0.2 * i as f64).collect())
}

// ------------------------------------------------------------------ Cosmos Policy

/// Cosmos's statistics file in its flat layout (`proprio_min`, …, `actions_max`).
pub fn cosmos_stats(layout: &Layout) -> DatasetStats {
    let (pmin, pmax) = ranges(layout.proprio_dim);
    let (amin, amax) = ranges(layout.action_dim);
    DatasetStats::from_value(
        "synthetic cosmos statistics",
        json!({"proprio_min": pmin, "proprio_max": pmax, "actions_min": amin, "actions_max": amax}),
    )
}

/// The tiny Cosmos config: golden widths, 4 blocks, the LIBERO layout at 4 × 4 latents.
pub fn cosmos_config() -> wamachine_cosmos::Config {
    let mut cfg = wamachine_cosmos::Config::from_golden_json(&json(COSMOS_JSON)).expect("golden cosmos config");
    let mut layout = Layout::libero();
    layout.latent_height = 4;
    layout.latent_width = 4;
    cfg.layout = layout;
    cfg.validate().expect("tiny cosmos config");
    cfg
}

fn cosmos_cfg(b: &Build) -> wamachine_cosmos::Config {
    if b.tiny_size() {
        cosmos_config()
    } else {
        wamachine_cosmos::Config::libero_2b()
    }
}

/// The Cosmos kit with the given statistics file.
pub fn cosmos_kit_with(b: &Build, stats: &DatasetStats) -> Result<CosmosKit> {
    let cfg = cosmos_cfg(b);
    let dit = CosmosDit::new(&cfg, b.vb(1))?;
    let (text_len, pre) =
        if b.tiny_size() { (16, cosmos::Preprocess::new((40, 40), 32)) } else { (512, cosmos::Preprocess::libero()) };
    CosmosKit::new(
        Denoiser::new(dit),
        vae(b, VAE21_JSON, wamachine_vae::Config::wan21(), cfg.in_channels)?,
        tokenizer(text_len, Clean::None)?,
        t5_encoder(b, cfg.crossattn_emb_channels)?,
        pre,
        stats,
    )
}

/// The tiny Cosmos kit with the given statistics file.
pub fn cosmos_kit(seed: u64, stats: &DatasetStats) -> Result<CosmosKit> {
    cosmos_kit_with(&Build::tiny(seed), stats)
}

/// Cosmos Policy end to end (tiny: cameras 40×40, model images 32×32; full: 256 → 224).
pub fn cosmos_with(b: &Build, mode: Mode) -> Result<WamPolicy<CosmosKit>> {
    let cfg = cosmos_cfg(b);
    let kit = cosmos_kit_with(b, &cosmos_stats(&cfg.layout))?;
    let scope = format!("branch.joint.track.joint.scope={}..", cfg.layout.conditioning_frames);
    let p = profile(COSMOS_TOML, cfg.num_blocks, &[scope])?;
    Ok(WamPolicy::new(kit, p, b.seed).with_mode(mode))
}

/// Cosmos Policy end to end at tiny size.
pub fn cosmos(seed: u64, mode: Mode) -> Result<WamPolicy<CosmosKit>> {
    cosmos_with(&Build::tiny(seed), mode)
}

// ------------------------------------------------------------------ Fast-WAM-IDM

/// Fast-WAM's statistics in the nested layout (`proprio: {min, max}`, `action: {min, max}`).
pub fn fastwam_stats(cfg: &wamachine_fastwam::config::Config) -> DatasetStats {
    let (pmin, pmax) = ranges(cfg.proprio_dim);
    let (amin, amax) = ranges(cfg.action.action_dim);
    DatasetStats::from_value(
        "synthetic fastwam statistics",
        json!({"proprio": {"min": pmin, "max": pmax}, "action": {"min": amin, "max": amax}}),
    )
}

/// The tiny Fast-WAM config: golden widths and sizes (3 × 4 × 8 latent, 8 actions), 32 text tokens.
pub fn fastwam_config() -> wamachine_fastwam::config::Config {
    let mut cfg =
        wamachine_fastwam::config::Config::from_golden_json(&json(FASTWAM_JSON)).expect("golden fastwam config");
    cfg.sizes.latent_frames = 3;
    cfg.sizes.latent_height = 4;
    cfg.sizes.latent_width = 8;
    cfg.sizes.text_len = 32;
    cfg.validate().expect("tiny fastwam config");
    cfg
}

fn fastwam_cfg(b: &Build) -> wamachine_fastwam::config::Config {
    if b.tiny_size() {
        fastwam_config()
    } else {
        wamachine_fastwam::config::Config::libero()
    }
}

/// Fast-WAM's actions executed per replan at the horizon (10 of 32 at full size).
fn fastwam_shift(cfg: &wamachine_fastwam::config::Config) -> Result<usize> {
    let full = wamachine_fastwam::config::Config::libero().sizes.action_horizon;
    let base = Profile::from_model_toml(FASTWAM_TOML).map_err(|e| bad("profile", e))?;
    Ok((base.branch("action").map_or(10, |b| b.track[0].shift) * cfg.sizes.action_horizon / full).max(1))
}

/// The Fast-WAM kit with the given statistics file.
pub fn fastwam_kit_with(b: &Build, stats: &DatasetStats) -> Result<FastWamKit> {
    let cfg = fastwam_cfg(b);
    let model = FastWam::new(&cfg, b.vb(2))?;
    let pre = if b.tiny_size() {
        fastwam::Preprocess { raw: (72, 72), size: (64, 64) }
    } else {
        fastwam::Preprocess::libero()
    };
    FastWamKit::new(
        model,
        vae(b, VAE22_JSON, wamachine_vae::Config::wan22(), cfg.video.in_dim)?,
        tokenizer(cfg.sizes.text_len, Clean::Whitespace)?,
        umt5(b, cfg.video.text_dim)?,
        pre,
        stats,
        fastwam_shift(&cfg)?,
        &b.device,
    )
}

/// The tiny Fast-WAM kit with the given statistics file.
pub fn fastwam_kit(seed: u64, stats: &DatasetStats) -> Result<FastWamKit> {
    fastwam_kit_with(&Build::tiny(seed), stats)
}

/// Fast-WAM-IDM end to end (tiny: cameras 72×72, model images 2 × 64×64; full: 256 → 2 × 224).
pub fn fastwam_with(b: &Build, mode: Mode) -> Result<WamPolicy<FastWamKit>> {
    let cfg = fastwam_cfg(b);
    let kit = fastwam_kit_with(b, &fastwam_stats(&cfg))?;
    let shift = format!("branch.action.track.action.shift={}", fastwam_shift(&cfg)?);
    let p = profile(FASTWAM_TOML, cfg.video.num_layers, &[shift])?;
    Ok(WamPolicy::new(kit, p, b.seed).with_mode(mode))
}

/// Fast-WAM-IDM end to end at tiny size.
pub fn fastwam(seed: u64, mode: Mode) -> Result<WamPolicy<FastWamKit>> {
    fastwam_with(&Build::tiny(seed), mode)
}

// ------------------------------------------------------------------ Motus

/// Motus's optional statistics (the action range of the OR state component), flat layout.
pub fn motus_stats(cfg: &wamachine_motus::Config) -> DatasetStats {
    let (amin, amax) = ranges(cfg.action.action_dim);
    DatasetStats::from_value("synthetic motus statistics", json!({"actions_min": amin, "actions_max": amax}))
}

/// The tiny Motus config: golden widths, 4 layer groups, 64 umT5 tokens (the scene prefix alone
/// is ~45 words).
pub fn motus_config() -> wamachine_motus::Config {
    let mut cfg = wamachine_motus::Config::from_golden_json(&json(MOTUS_JSON)).expect("golden motus config");
    cfg.video.text_len = 64;
    cfg.validate().expect("tiny motus config");
    cfg
}

/// Motus end to end (tiny: head and wrist cameras 24×32, model image 64×64; full: RoboTwin
/// 240×320 cameras → 384×320).
pub fn motus_with(b: &Build, mode: Mode) -> Result<WamPolicy<MotusKit>> {
    let cfg = if b.tiny_size() { motus_config() } else { wamachine_motus::Config::robotwin2() };
    let qcfg = cfg.vlm.clone();
    let model = Motus::new(&cfg, b.vb(3))?;
    let vlm = Qwen3VL::new(&qcfg, b.vb(4))?;
    let (ip, pre) = if b.tiny_size() {
        // the tiny image (64 × 64) is below Qwen's min_pixels: no smart resize at this size
        (
            ImageProcessor { min_pixels: 0, ..ImageProcessor::for_config(&qcfg) },
            motus::Preprocess { head: (24, 32), wrist_raw: (24, 32), wrist: (12, 16), size: (64, 64) },
        )
    } else {
        (ImageProcessor::for_config(&qcfg), motus::Preprocess::robotwin())
    };
    let processor = Processor::new(qwen_tokenizer(&qcfg)?, ip, &qcfg)?;
    let kit = MotusKit::new(
        model,
        vae(b, VAE22_JSON, wamachine_vae::Config::wan22(), cfg.video.in_dim)?,
        vlm,
        processor,
        tokenizer(cfg.video.text_len, Clean::Whitespace)?,
        umt5(b, cfg.video.text_dim)?,
        pre,
        3,
        Some(&motus_stats(&cfg)),
        &b.device,
    )?;
    let p = profile(MOTUS_TOML, cfg.num_layers(), &[])?;
    Ok(WamPolicy::new(kit, p, b.seed).with_mode(mode))
}

/// Motus end to end at tiny size.
pub fn motus(seed: u64, mode: Mode) -> Result<WamPolicy<MotusKit>> {
    motus_with(&Build::tiny(seed), mode)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn qwen_tokenizer_carries_the_configs_vision_ids() {
        // tiny (golden Motus VLM) and full (Qwen3-VL-2B) ids both pass the processor's check
        for cfg in [motus_config().vlm, wamachine_motus::Config::robotwin2().vlm] {
            let p = Processor::new(qwen_tokenizer(&cfg).unwrap(), ImageProcessor::for_config(&cfg), &cfg).unwrap();
            let ids = p.encode(&wamachine_qwen3vl::text_then_image_turn("stack the cups", 2)).unwrap();
            assert_eq!(ids.iter().filter(|&&i| i == cfg.image_token_id).count(), 2);
            assert!(ids.contains(&cfg.vision_start_token_id) && ids.contains(&cfg.vision_end_token_id));
            assert!(ids.iter().all(|&i| (i as usize) < cfg.text.vocab_size), "{ids:?}");
        }
    }

    #[test]
    fn full_size_splits_are_the_profiles() {
        // the fit is the identity at full depth
        assert_eq!(scale_split(2, 4, 24, 28, 28), (2, 4, 24));
        assert_eq!(scale_split(2, 7, 26, 30, 30), (2, 7, 26));
        assert_eq!(scale_split(2, 4, 24, 28, 4), (1, 2, 3));
        let p = profile(COSMOS_TOML, 28, &[]).unwrap();
        assert_eq!(p, Profile::from_model_toml(COSMOS_TOML).unwrap());
    }
}
