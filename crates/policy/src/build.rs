//! One builder per model ([`cosmos`], [`fastwam`], [`motus`], and [`any`] for a model chosen at
//! run time): the DiT at a [`Size`] or from a config file, with seeded random weights
//! ([`RandomBackend`]) or a checkpoint (loaded strictly by the official key names), its
//! encoders, the instruction encoder, dataset statistics, and the WAMachine profile of
//! `models/<id>.toml` fitted to the built depth ([`fit_profile`]) — as a ready [`WamPolicy`].
//! Everything is embedded (configs, profiles, the tokenizers): no file is read but a checkpoint.
//!
//! | size | cosmos | fastwam | motus |
//! |---|---|---|---|
//! | `small` (tests) | golden widths, 4 blocks, latent 16 × 9 × 4 × 4, cameras 2 × 40² → 32² | video D64 / action D32, 4 + 4 layers, latent 16 × 3 × 4 × 8, 8 actions, cameras 2 × 72² → 64² | D64 / D32 / D16, 4 groups, latent 8 × 3 × 4 × 4, head 24×32 + wrists → 64² |
//! | `tiny` (demo, CPU bench) | the same at 8 blocks | 8 + 8 layers | 8 groups |
//! | `full` | Cosmos-Predict2-2B + Wan2.1 VAE + T5-11B, LIBERO 256² → 224² | Fast-WAM 6B + Wan2.2 VAE + umT5-XXL, LIBERO | Motus 8B + Wan2.2 VAE + umT5-XXL + Qwen3-VL-2B, RoboTwin |
//!
//! At `small` and `tiny` size the encoders are small networks of the golden widths (VAEs with the
//! DiT's latent channels, 2-layer T5 / umT5, the golden Qwen3-VL). Tokenizers are word-level
//! (`fixtures/t5-tokenizer.json`; the Qwen one built in code with the config's vision-token
//! ids — real prompts map mostly to `<unk>`, which changes no cost); dataset statistics are
//! synthetic (dimension i in `[−1 − 0.1 i, 1 + 0.2 i]`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device};
use serde_json::{json, Value};
use wamachine_core::checkpoint::{HubSettings, MetaBackend, ModelFiles, RandomBackend};
use wamachine_cosmos::{CosmosDit, Denoiser, Layout};
use wamachine_fastwam::FastWam;
use wamachine_motus::Motus;
use wamachine_qwen3vl::{text_then_image_turn, ImageProcessor, Processor, Qwen3VL};
use wamachine_stateful::{ModelSpec, Profile, WamModel};
use wamachine_text::{Clean, T5Encoder, TextTokenizer, TokenizerConfig, Umt5Encoder};
use wamachine_vae::WanVae;

use crate::adapter::Adapter;
use crate::cosmos::{self, CosmosAdapter, CosmosEncoder};
use crate::error::{PolicyError, Result};
use crate::fastwam::{self, FastWamAdapter, FastWamCode, FastWamEncoder};
use crate::motus::{self, MotusAdapter, MotusEncoders};
use crate::policy::{Policy, WamPolicy};
use crate::stats::DatasetStats;
use crate::text::TextStage;

const COSMOS_JSON: &str = include_str!("../../../tests/golden/cosmos/config.json");
const FASTWAM_JSON: &str = include_str!("../../../tests/golden/fastwam/config.json");
const MOTUS_JSON: &str = include_str!("../../../tests/golden/motus/config.json");
const VAE21_JSON: &str = include_str!("../../../tests/golden/vae21/config.json");
const VAE22_JSON: &str = include_str!("../../../tests/golden/vae22/config.json");
/// Word-level T5-style tokenizer (`<pad>` 0, `</s>` 1, `<unk>` 2) covering the prompt templates,
/// embedded.
const T5_TOKENIZER_JSON: &str = include_str!("../fixtures/t5-tokenizer.json");

/// Vocabulary of the small text encoders (≥ the tokenizer fixture's 74 ids).
const SMALL_VOCAB: usize = 128;

/// Model ids (CONVENTIONS "Names").
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ModelId {
    /// Cosmos Policy (Cosmos-Predict2-2B fine-tuned for LIBERO).
    Cosmos,
    /// Fast-WAM-IDM (Wan2.2-TI2V-5B video DiT + 1B action DiT).
    Fastwam,
    /// Motus (video / action / understanding experts, RoboTwin 2.0).
    Motus,
}

impl ModelId {
    pub const ALL: [ModelId; 3] = [ModelId::Cosmos, ModelId::Fastwam, ModelId::Motus];

    pub fn as_str(&self) -> &'static str {
        match self {
            ModelId::Cosmos => "cosmos",
            ModelId::Fastwam => "fastwam",
            ModelId::Motus => "motus",
        }
    }

    pub fn title(&self) -> &'static str {
        match self {
            ModelId::Cosmos => "Cosmos Policy",
            ModelId::Fastwam => "Fast-WAM-IDM",
            ModelId::Motus => "Motus",
        }
    }

    /// `models/<id>.toml`, embedded: the full-size `[model]` and the `[profile]`.
    pub fn model_file(&self) -> &'static str {
        match self {
            ModelId::Cosmos => include_str!("../../../models/cosmos.toml"),
            ModelId::Fastwam => include_str!("../../../models/fastwam.toml"),
            ModelId::Motus => include_str!("../../../models/motus.toml"),
        }
    }

    /// The `[profile]` of [`ModelId::model_file`].
    pub fn profile(&self) -> Profile {
        Profile::from_model_toml(self.model_file()).expect("the embedded model file has a valid [profile]")
    }
}

impl std::fmt::Display for ModelId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for ModelId {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| PolicyError::Usage(format!("unknown model `{s}` (models: cosmos, fastwam, motus)")))
    }
}

/// Which configs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Size {
    /// The golden widths and depth (4 layers; seconds on a CPU).
    Small,
    /// The golden widths at 8 layers, so Residual Rescaling has a middle to skip.
    Tiny,
    /// The released architectures (billions of parameters: a GPU and bf16).
    Full,
}

impl Size {
    pub fn as_str(&self) -> &'static str {
        match self {
            Size::Small => "small",
            Size::Tiny => "tiny",
            Size::Full => "full",
        }
    }

    fn layers(&self) -> Option<usize> {
        match self {
            Size::Small => None,
            Size::Tiny => Some(8),
            Size::Full => None,
        }
    }
}

impl std::str::FromStr for Size {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self> {
        [Size::Small, Size::Tiny, Size::Full]
            .into_iter()
            .find(|z| z.as_str() == s)
            .ok_or_else(|| PolicyError::Usage(format!("unknown size `{s}` (sizes: small, tiny, full)")))
    }
}

/// Where the DiT weights came from.
#[derive(Clone, Debug, PartialEq)]
pub enum Weights {
    Random { seed: u64 },
    Checkpoint(PathBuf),
}

impl std::fmt::Display for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Weights::Random { seed } => write!(f, "seeded random weights (seed {seed})"),
            Weights::Checkpoint(p) => write!(f, "checkpoint {}", p.display()),
        }
    }
}

/// What to build.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    pub size: Size,
    pub device: Device,
    /// Dtype of every network.
    pub dtype: DType,
    /// DiT weights: a checkpoint file, or `owner/name[:file]` from the Hugging Face cache, else
    /// downloaded into it (`owner/name` also fetches the model's other files, [`ModelFiles`]);
    /// default: seeded random weights.
    pub checkpoint: Option<String>,
    /// A DiT config overriding the size's: a golden-style `config.json` or a model file with a
    /// `[model]` table (the encoders follow the size; the profile is fitted to its depth).
    pub config: Option<PathBuf>,
    /// Seed of the random weights and of the per-(episode, replan) noise.
    pub seed: u64,
    /// On a CUDA device, replay the block segments as CUDA graphs.
    pub cuda_graphs: bool,
}

impl BuildOptions {
    /// `size` on the CPU in f32, random weights of `seed`.
    pub fn cpu(size: Size, seed: u64) -> Self {
        Self { size, device: Device::Cpu, dtype: DType::F32, checkpoint: None, config: None, seed, cuda_graphs: false }
    }

    fn full(&self) -> bool {
        self.size == Size::Full
    }

    /// Random weights for network `salt` (1 DiT, 11 VAE, 12 umT5, 13 T5, 4 VLM).
    fn vb(&self, salt: u64) -> candle_nn::VarBuilder<'static> {
        RandomBackend::new(self.seed.wrapping_mul(0x9e37_79b9).wrapping_add(salt)).var_builder(self.dtype, &self.device)
    }

    /// The DiT weights, and a note on the checkpoint's other files of `files` (not loaded yet).
    fn weights(&self, files: &ModelFiles) -> Result<(Weights, Vec<String>)> {
        let Some(spec) = &self.checkpoint else {
            return Ok((Weights::Random { seed: self.seed }, vec![]));
        };
        let resolved = files.resolve(spec, &HubSettings::from_env()).map_err(|e| {
            PolicyError::Usage(format!("resolving checkpoint `{spec}` (a file or owner/name[:file]): {e}"))
        })?;
        let notes = resolved.others_line().map(|line| format!("checkpoint files not loaded by this build: {line}"));
        Ok((Weights::Checkpoint(resolved.dit), notes.into_iter().collect()))
    }
}

/// A built policy and what to say about it.
pub struct Built<P> {
    pub policy: P,
    /// Human-readable size, e.g. `D128-L8 (4.1M)`.
    pub label: String,
    /// Parameters of the DiT(s).
    pub params: usize,
    pub weights: Weights,
    /// What the profile fit changed, and other remarks for the output.
    pub notes: Vec<String>,
}

impl<A: Adapter> Built<WamPolicy<A>> {
    fn boxed(self) -> Built<Box<dyn Policy>> {
        Built {
            policy: Box::new(self.policy),
            label: self.label,
            params: self.params,
            weights: self.weights,
            notes: self.notes,
        }
    }
}

/// Builds the policy of `model`.
pub fn any(model: ModelId, opts: &BuildOptions) -> Result<Built<Box<dyn Policy>>> {
    Ok(match model {
        ModelId::Cosmos => cosmos(opts)?.boxed(),
        ModelId::Fastwam => fastwam(opts)?.boxed(),
        ModelId::Motus => motus(opts)?.boxed(),
    })
}

fn json(text: &str) -> Value {
    serde_json::from_str(text).expect("embedded JSON is valid")
}

fn bad(what: &str, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Model(format!("{what}: {e}"))
}

/// A `--config` file: JSON (golden layout) or TOML (a model file's `[model]` table).
enum ConfigFile {
    Json(Value),
    Toml(String),
}

fn read_config(path: &Path) -> Result<ConfigFile> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| PolicyError::Usage(format!("reading config {}: {e}", path.display())))?;
    if path.extension().is_some_and(|e| e == "json") || text.trim_start().starts_with('{') {
        let v = serde_json::from_str(&text)
            .map_err(|e| PolicyError::Usage(format!("config {} is not valid JSON: {e}", path.display())))?;
        Ok(ConfigFile::Json(v))
    } else {
        Ok(ConfigFile::Toml(text))
    }
}

fn fmt_params(n: usize) -> String {
    if n >= 1_000_000_000 {
        format!("{:.2}B", n as f64 / 1e9)
    } else if n >= 1_000_000 {
        format!("{:.1}M", n as f64 / 1e6)
    } else {
        format!("{:.0}k", n as f64 / 1e3)
    }
}

// ------------------------------------------------------------------ encoders

/// The VAE: a golden config with `z_dim` latent channels (tables cut), or the released one.
fn vae(opts: &BuildOptions, golden: &str, full: wamachine_vae::Config, z_dim: usize) -> Result<WanVae> {
    let cfg = if opts.full() {
        full
    } else {
        let mut cfg = wamachine_vae::Config::from_golden_json(&json(golden)).map_err(|e| bad("small vae", e))?;
        cfg.z_dim = z_dim;
        cfg.latent_mean.truncate(z_dim);
        cfg.latent_std.truncate(z_dim);
        cfg
    };
    Ok(WanVae::new(&cfg, opts.vb(11))?)
}

/// umT5: at width `dim` (2 layers, 4 heads) when small, Wan's umT5-XXL at full size.
fn umt5(opts: &BuildOptions, dim: usize) -> Result<Umt5Encoder> {
    let cfg = if opts.full() {
        wamachine_text::Config::umt5_xxl()
    } else {
        wamachine_text::Config {
            vocab: SMALL_VOCAB,
            dim,
            dim_attn: dim,
            dim_ffn: 2 * dim,
            num_heads: 4,
            num_layers: 2,
            num_buckets: 8,
            max_distance: 16,
            eps: 1e-6,
        }
    };
    Ok(Umt5Encoder::new(&cfg, opts.vb(12))?)
}

/// candle's T5 encoder: at width `dim` (2 layers, 4 heads, ReLU FFN) when small, T5-11B at full.
fn t5_encoder(opts: &BuildOptions, dim: usize) -> Result<T5Encoder> {
    let mut cfg = wamachine_text::t5_11b();
    if !opts.full() {
        cfg.vocab_size = SMALL_VOCAB;
        cfg.d_model = dim;
        cfg.d_kv = dim / 4;
        cfg.num_heads = 4;
        cfg.d_ff = 2 * dim;
        cfg.num_layers = 2;
        cfg.num_decoder_layers = Some(2);
        cfg.relative_attention_num_buckets = 8;
        cfg.relative_attention_max_distance = 16;
    }
    Ok(T5Encoder::new(&cfg, opts.vb(13))?)
}

fn tokenizer(text_len: usize, clean: Clean) -> Result<TextTokenizer> {
    let cfg = TokenizerConfig { text_len, clean };
    Ok(TextTokenizer::from_json(T5_TOKENIZER_JSON, cfg, "fixtures/t5-tokenizer.json")?)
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

/// Synthetic dataset statistics: dimension i in `[−1 − 0.1 i, 1 + 0.2 i]`.
fn ranges(dims: usize) -> (Vec<f64>, Vec<f64>) {
    ((0..dims).map(|i| -1.0 - 0.1 * i as f64).collect(), (0..dims).map(|i| 1.0 + 0.2 * i as f64).collect())
}

// ------------------------------------------------------------------ profile fit

/// The layer split `(q, s, e, L)` scaled to `layers`, keeping `0 < q < s < e < L`.
pub fn scale_split(q: usize, s: usize, e: usize, l: usize, layers: usize) -> Option<(usize, usize, usize)> {
    if layers < 4 {
        return None;
    }
    let r = |x: usize| ((x * layers) as f64 / l as f64).round() as usize;
    let q2 = r(q).clamp(1, layers - 3);
    let s2 = r(s).clamp(q2 + 1, layers - 2);
    let e2 = r(e).clamp(s2 + 1, layers - 1);
    Some((q2, s2, e2))
}

/// Fits a profile written for the full-size model to `spec`: scales each branch's layer split
/// to the model's depth, then applies `extra` overrides (what else depends on the size).
/// Returns the profile and a note of what changed.
pub fn fit_profile(
    id: &str,
    mut profile: Profile,
    spec: &ModelSpec,
    extra: &[String],
) -> Result<(Profile, Vec<String>)> {
    let mut sets = Vec::new();
    for (bp, bs) in profile.branch.iter().zip(&spec.branches) {
        let sp = bp.split;
        if sp.l != bs.num_layers {
            let Some((q, s, e)) = scale_split(sp.q, sp.s, sp.e, sp.l, bs.num_layers) else {
                return Err(PolicyError::Usage(format!(
                    "{id}: branch `{}` has {} layers; Residual Rescaling needs at least 4",
                    bp.name, bs.num_layers
                )));
            };
            sets.push(format!("branch.{}.split={{ q = {q}, s = {s}, e = {e}, L = {} }}", bp.name, bs.num_layers));
        }
    }
    let base = profile.clone();
    for set in extra {
        let mut probe = base.clone();
        probe.apply_override(set).map_err(|e| bad("profile fit", e))?;
        if probe != base {
            sets.push(set.clone());
        }
    }
    profile
        .apply_overrides(sets.iter().map(String::as_str))
        .map_err(|e| bad(&format!("fitting the {id} profile"), e))?;
    let notes =
        if sets.is_empty() { vec![] } else { vec![format!("profile fitted to the model: {}", sets.join(", "))] };
    Ok((profile, notes))
}

fn graphs_note(on: bool, what: &str, notes: &mut Vec<String>) {
    if on {
        notes.push(format!("CUDA graphs: {what}, captured at its first call"));
    }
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

/// The Cosmos config of a size: golden widths with the LIBERO layout at 4 × 4 latents (4 or 8
/// blocks), or Cosmos-Predict2-2B.
pub fn cosmos_config(size: Size) -> wamachine_cosmos::Config {
    if size == Size::Full {
        return wamachine_cosmos::Config::libero_2b();
    }
    let mut cfg = wamachine_cosmos::Config::from_golden_json(&json(COSMOS_JSON)).expect("golden cosmos config");
    let mut layout = Layout::libero();
    layout.latent_height = 4;
    layout.latent_width = 4;
    cfg.layout = layout;
    if let Some(l) = size.layers() {
        cfg.num_blocks = l;
    }
    cfg.validate().expect("the small cosmos config is valid");
    cfg
}

fn cosmos_dit_config(opts: &BuildOptions) -> Result<wamachine_cosmos::Config> {
    use wamachine_cosmos::Config;
    Ok(match &opts.config {
        Some(path) => match read_config(path)? {
            ConfigFile::Json(v) => Config::from_golden_json(&v),
            ConfigFile::Toml(t) => Config::from_toml_str(&t),
        }
        .map_err(|e| PolicyError::Usage(format!("cosmos config {}: {e}", path.display())))?,
        None => cosmos_config(opts.size),
    })
}

/// Cosmos Policy end to end: the DiT, the Wan2.1 VAE, T5, LIBERO preprocessing (cameras 40² →
/// 32² at small and tiny size, 256² → 224² at full size).
pub fn cosmos(opts: &BuildOptions) -> Result<Built<WamPolicy<CosmosAdapter>>> {
    let cfg = cosmos_dit_config(opts)?;
    let (weights, file_notes) = opts.weights(&ModelFiles::cosmos_policy())?;
    let meta = MetaBackend::new();
    CosmosDit::new(&cfg, meta.var_builder(opts.dtype, &Device::Cpu)).map_err(|e| bad("cosmos (meta)", e))?;
    let dit = match &weights {
        Weights::Random { .. } => CosmosDit::new(&cfg, opts.vb(1))?,
        Weights::Checkpoint(p) => CosmosDit::load(&cfg, p, opts.dtype, &opts.device).map_err(|e| {
            PolicyError::Usage(format!("loading cosmos from {} (use --config for another size): {e}", p.display()))
        })?,
    };
    let vae = vae(opts, VAE21_JSON, wamachine_vae::Config::wan21(), cfg.in_channels)?;
    let side = cfg.layout.latent_height * vae.config().spatial_stride();
    let preprocess = if opts.full() {
        cosmos::Preprocess::libero()
    } else {
        cosmos::Preprocess::new((side + side / 4, side + side / 4), side)
    };
    let text_len = if opts.full() { 512 } else { 16 };
    let text = TextStage::new(tokenizer(text_len, Clean::None)?, t5_encoder(opts, cfg.crossattn_emb_channels)?);
    let adapter = CosmosAdapter::new(Denoiser::new(dit), [3, side, side])
        .with_encoder(CosmosEncoder::Vae { vae: Arc::new(vae), preprocess })?
        .with_stats(&cosmos_stats(&cfg.layout))?
        .with_cuda_graphs(opts.cuda_graphs);
    let scope = format!("branch.joint.track.joint.scope={}..", cfg.layout.conditioning_frames);
    let (profile, mut notes) = fit_profile("cosmos", ModelId::Cosmos.profile(), adapter.spec(), &[scope])?;
    graphs_note(adapter.cuda_graphs(), "every block segment", &mut notes);
    notes.extend(file_notes);
    let params = meta.param_count();
    let label = format!("D{}-L{} ({})", cfg.model_channels, cfg.num_blocks, fmt_params(params));
    let policy = WamPolicy::new(adapter, Box::new(text), profile, opts.seed);
    Ok(Built { policy, label, params, weights, notes })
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

/// The Fast-WAM config of a size: golden widths and sizes (3 × 4 × 8 latent, 8 actions, 32 text
/// tokens; 4 + 4 or 8 + 8 layers), or the released LIBERO model.
pub fn fastwam_config(size: Size) -> wamachine_fastwam::config::Config {
    use wamachine_fastwam::config::Config;
    if size == Size::Full {
        return Config::libero();
    }
    let mut cfg = Config::from_golden_json(&json(FASTWAM_JSON)).expect("golden fastwam config");
    cfg.sizes.latent_frames = 3;
    cfg.sizes.latent_height = 4;
    cfg.sizes.latent_width = 8;
    cfg.sizes.text_len = 32;
    if let Some(l) = size.layers() {
        cfg.video.num_layers = l;
        cfg.action.num_layers = l;
    }
    cfg.validate().expect("the small fastwam config is valid");
    cfg
}

fn fastwam_dit_config(opts: &BuildOptions) -> Result<wamachine_fastwam::config::Config> {
    use wamachine_fastwam::config::Config;
    Ok(match &opts.config {
        Some(path) => match read_config(path)? {
            ConfigFile::Json(v) => Config::from_golden_json(&v),
            ConfigFile::Toml(t) => Config::from_model_toml(&t),
        }
        .map_err(|e| PolicyError::Usage(format!("fastwam config {}: {e}", path.display())))?,
        None => fastwam_config(opts.size),
    })
}

/// Fast-WAM's actions executed per replan at the horizon: 10 of 32 at full size, scaled.
fn fastwam_shift(cfg: &wamachine_fastwam::config::Config) -> usize {
    let full = wamachine_fastwam::config::Config::libero().sizes.action_horizon;
    let base = ModelId::Fastwam.profile();
    (base.branch("action").map_or(10, |b| b.track[0].shift) * cfg.sizes.action_horizon / full).max(1)
}

/// Fast-WAM-IDM end to end: both DiTs, the Wan2.2 VAE, umT5, LIBERO preprocessing (cameras
/// 72² → 2 × 64² at small and tiny size, 256² → 2 × 224² at full size).
pub fn fastwam(opts: &BuildOptions) -> Result<Built<WamPolicy<FastWamAdapter>>> {
    let cfg = fastwam_dit_config(opts)?;
    let (weights, file_notes) = opts.weights(&ModelFiles::fastwam())?;
    let meta = MetaBackend::new();
    FastWam::new(&cfg, meta.var_builder(opts.dtype, &Device::Cpu)).map_err(|e| bad("fastwam (meta)", e))?;
    let model = match &weights {
        Weights::Random { .. } => FastWam::new(&cfg, opts.vb(2))?,
        Weights::Checkpoint(p) => FastWam::load(&cfg, p, opts.dtype, &opts.device).map_err(|e| {
            PolicyError::Usage(format!("loading fastwam from {} (use --config for another size): {e}", p.display()))
        })?,
    };
    let vae = vae(opts, VAE22_JSON, wamachine_vae::Config::wan22(), cfg.video.in_dim)?;
    let stride = vae.config().spatial_stride();
    let preprocess = if opts.full() {
        fastwam::Preprocess::libero()
    } else {
        let (h, w) = (cfg.sizes.latent_height * stride, cfg.sizes.latent_width * stride / 2);
        fastwam::Preprocess { raw: (h + h / 8, w + w / 8), size: (h, w) }
    };
    let (h, w) = preprocess.size;
    let shift = fastwam_shift(&cfg);
    let encoder = FastWamEncoder {
        code: FastWamCode::Vae { vae: Arc::new(vae), preprocess },
        replan_steps: shift,
        video_ratio: 4,
    };
    let text = TextStage::new(tokenizer(cfg.sizes.text_len, Clean::Whitespace)?, umt5(opts, cfg.video.text_dim)?);
    let adapter = FastWamAdapter::new(model, [3, h, w])
        .with_encoder(encoder)?
        .with_stats(&fastwam_stats(&cfg))?
        .with_cuda_graphs(opts.cuda_graphs);
    // RTC executes what the model executes natively (the TR shift), half of it frozen
    let base = ModelId::Fastwam.profile();
    let mut fit = vec![format!("branch.action.track.action.shift={shift}")];
    if let Some(rtc) = &base.baselines.rtc {
        let schedule = serde_json::to_value(rtc.schedule).map_err(|e| bad("rtc schedule", e))?;
        fit.push(format!(
            "baselines.rtc={{ delay = {}, execute = {shift}, max_guidance = {:?}, schedule = {schedule} }}",
            shift / 2,
            rtc.max_guidance
        ));
    }
    let (profile, mut notes) = fit_profile("fastwam", base, adapter.spec(), &fit)?;
    graphs_note(adapter.cuda_graphs(), "every block segment of both experts", &mut notes);
    notes.extend(file_notes);
    let params = meta.param_count();
    let label = format!(
        "video D{}-L{}, action D{}-L{} ({})",
        cfg.video.hidden_dim,
        cfg.video.num_layers,
        cfg.action.hidden_dim,
        cfg.action.num_layers,
        fmt_params(params)
    );
    let policy = WamPolicy::new(adapter, Box::new(text), profile, opts.seed);
    Ok(Built { policy, label, params, weights, notes })
}

// ------------------------------------------------------------------ Motus

/// Motus's optional statistics (the action range of the OR state component), flat layout.
pub fn motus_stats(cfg: &wamachine_motus::Config) -> DatasetStats {
    let (amin, amax) = ranges(cfg.action.action_dim);
    DatasetStats::from_value("synthetic motus statistics", json!({"actions_min": amin, "actions_max": amax}))
}

/// The Motus config of a size: golden widths, 64 umT5 tokens (the scene prefix alone is ~45
/// words), 4 or 8 layer groups; or the RoboTwin 2.0 model.
pub fn motus_config(size: Size) -> wamachine_motus::Config {
    if size == Size::Full {
        return wamachine_motus::Config::robotwin2();
    }
    let mut cfg = wamachine_motus::Config::from_golden_json(&json(MOTUS_JSON)).expect("golden motus config");
    cfg.video.text_len = 64;
    if let Some(l) = size.layers() {
        cfg.video.num_layers = l;
        cfg.action.num_layers = l;
        cfg.und.num_layers = l;
    }
    cfg.validate().expect("the small motus config is valid");
    cfg
}

fn motus_dit_config(opts: &BuildOptions) -> Result<wamachine_motus::Config> {
    use wamachine_motus::Config;
    Ok(match &opts.config {
        Some(path) => match read_config(path)? {
            ConfigFile::Json(v) => Config::from_golden_json(&v),
            ConfigFile::Toml(t) => Config::from_model_file(&t),
        }
        .map_err(|e| PolicyError::Usage(format!("motus config {}: {e}", path.display())))?,
        None => motus_config(opts.size),
    })
}

/// Motus end to end: the experts, the Wan2.2 VAE, Qwen3-VL, umT5 (small and tiny: head and
/// wrist cameras 24×32, model image 64×64; full: RoboTwin 240×320 cameras → 384×320).
pub fn motus(opts: &BuildOptions) -> Result<Built<WamPolicy<MotusAdapter>>> {
    let cfg = motus_dit_config(opts)?;
    let (weights, file_notes) = opts.weights(&ModelFiles::motus())?;
    let meta = MetaBackend::new();
    Motus::new(&cfg, meta.var_builder(opts.dtype, &Device::Cpu)).map_err(|e| bad("motus (meta)", e))?;
    let model = match &weights {
        Weights::Random { .. } => Motus::new(&cfg, opts.vb(3))?,
        Weights::Checkpoint(p) => wamachine_motus::load(&cfg, p, opts.dtype, &opts.device).map_err(|e| {
            PolicyError::Usage(format!("loading motus from {} (use --config for another size): {e}", p.display()))
        })?,
    };
    let qcfg = cfg.vlm.clone();
    let vlm = Qwen3VL::new(&qcfg, opts.vb(4))?;
    let (ip, preprocess) = if opts.full() {
        (ImageProcessor::for_config(&qcfg), motus::Preprocess::robotwin())
    } else {
        // the small image (64 × 64) is below Qwen's min_pixels: no smart resize at this size
        (
            ImageProcessor { min_pixels: 0, ..ImageProcessor::for_config(&qcfg) },
            motus::Preprocess { head: (24, 32), wrist_raw: (24, 32), wrist: (12, 16), size: (64, 64) },
        )
    };
    let processor = Processor::new(qwen_tokenizer(&qcfg)?, ip, &qcfg)?;
    let vae = vae(opts, VAE22_JSON, wamachine_vae::Config::wan22(), cfg.video.in_dim)?;
    let s = vae.config().spatial_stride();
    let (h, w) = preprocess.size;
    let image_tokens = (h / processor.image_processor().patch_size) * (w / processor.image_processor().patch_size)
        / (processor.image_processor().merge_size * processor.image_processor().merge_size);
    let vlm_tokens = processor.encode(&text_then_image_turn(motus::SCENE_PREFIX, image_tokens))?.len();
    let encoders = MotusEncoders { vae: Arc::new(vae), vlm: Arc::new(vlm), processor: Arc::new(processor), preprocess };
    let text = TextStage::new(tokenizer(cfg.video.text_len, Clean::Whitespace)?, umt5(opts, cfg.video.text_dim)?);
    let adapter = MotusAdapter::new(model, (3, h / s, w / s), vlm_tokens, [3, h, w])
        .with_encoders(encoders)?
        .with_stats(&motus_stats(&cfg))?
        .with_cuda_graphs(opts.cuda_graphs);
    let (profile, mut notes) = fit_profile("motus", ModelId::Motus.profile(), adapter.spec(), &[])?;
    graphs_note(adapter.cuda_graphs(), "every segment of coupled groups", &mut notes);
    notes.extend(file_notes);
    let params = meta.param_count();
    let label = format!(
        "video D{} / action D{} / und D{}, {} groups ({})",
        cfg.video.dim,
        cfg.action.dim,
        cfg.und.dim,
        cfg.num_layers(),
        fmt_params(params)
    );
    let policy = WamPolicy::new(adapter, Box::new(text), profile, opts.seed);
    Ok(Built { policy, label, params, weights, notes })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_scale_like_the_hand_fitted_profiles() {
        // models/tiny/tiny.toml (Cosmos 28 → 8) and the golden configs (→ 4)
        assert_eq!(scale_split(2, 4, 24, 28, 8), Some((1, 2, 7)));
        assert_eq!(scale_split(2, 4, 24, 28, 4), Some((1, 2, 3)));
        assert_eq!(scale_split(2, 7, 26, 30, 4), Some((1, 2, 3)));
        assert_eq!(scale_split(2, 4, 26, 30, 30), Some((2, 4, 26)));
        assert_eq!(scale_split(2, 4, 24, 28, 3), None);
    }

    #[test]
    fn the_fit_is_the_identity_at_full_depth() {
        let spec = cosmos(&BuildOptions::cpu(Size::Small, 1)).unwrap().policy.spec().clone();
        let mut full = spec.clone();
        full.branches[0].num_layers = 28;
        let base = ModelId::Cosmos.profile();
        let (p, notes) = fit_profile("cosmos", base.clone(), &full, &[]).unwrap();
        assert_eq!((p, notes), (base.clone(), vec![]));
        let (p, notes) = fit_profile("cosmos", base, &spec, &[]).unwrap();
        assert_eq!(p.branch[0].split.l, 4);
        assert!(notes[0].contains("q = 1, s = 2, e = 3, L = 4"), "{notes:?}");
    }

    #[test]
    fn qwen_tokenizer_carries_the_configs_vision_ids() {
        // small (golden Motus VLM) and full (Qwen3-VL-2B) ids both pass the processor's check
        for cfg in [motus_config(Size::Small).vlm, wamachine_motus::Config::robotwin2().vlm] {
            let p = Processor::new(qwen_tokenizer(&cfg).unwrap(), ImageProcessor::for_config(&cfg), &cfg).unwrap();
            let ids = p.encode(&wamachine_qwen3vl::text_then_image_turn("stack the cups", 2)).unwrap();
            assert_eq!(ids.iter().filter(|&&i| i == cfg.image_token_id).count(), 2);
            assert!(ids.contains(&cfg.vision_start_token_id) && ids.contains(&cfg.vision_end_token_id));
            assert!(ids.iter().all(|&i| (i as usize) < cfg.text.vocab_size), "{ids:?}");
        }
    }

    #[test]
    fn every_size_builds_its_config() {
        for size in [Size::Small, Size::Tiny] {
            cosmos_config(size);
            fastwam_config(size);
            motus_config(size);
        }
        assert_eq!(cosmos_config(Size::Tiny).num_blocks, 8);
        assert_eq!("tiny".parse::<Size>().unwrap(), Size::Tiny);
        assert!("huge".parse::<Size>().unwrap_err().to_string().contains("small, tiny, full"));
        assert_eq!("motus".parse::<ModelId>().unwrap(), ModelId::Motus);
    }
}
