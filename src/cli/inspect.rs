//! `wamachine inspect --checkpoint PATH|HF-ID`: what a checkpoint holds and which model it is.
//!
//! Detection: for every known architecture (the three WAMs and the two Wan VAEs) and each of
//! its key maps (`wamachine_core::checkpoint::KeyMap`), the file's keys are mapped; the
//! architecture's own key set is taken from its crate, built at no cost with a `MetaBackend`
//! at full size with the layer counts read off the file (`blocks.N`), so a smaller config of
//! the architecture (fewer layers, other widths) matches by name. The score is the Jaccard
//! overlap of the two key sets; the closest architecture is reported with its missing and
//! unexpected keys, and the tensors whose shape differs from the full-size model.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use candle_core::{DType, Device};
use wamachine_core::checkpoint::{resolve, Checkpoint, Format, KeyMap, MetaBackend, StoredDtype, TensorInfo};

#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    /// The checkpoint: a file (safetensors or torch.save zip: .pt/.pth/.bin) or
    /// `owner/name[:file]` in the local Hugging Face cache.
    #[arg(long, value_name = "PATH|HF-ID")]
    checkpoint: String,
    /// Do not list every tensor (only the summary and the match).
    #[arg(long)]
    no_keys: bool,
    /// Show at most this many missing / unexpected / mis-shaped keys each (0: all).
    #[arg(long, default_value_t = 20)]
    limit: usize,
}

/// An architecture's full-size keys with their shapes, and a one-line description.
type ExpectedKeys = (BTreeMap<String, Vec<usize>>, String);

/// An architecture inspect knows.
struct Architecture {
    id: &'static str,
    title: &'static str,
    /// Key maps to try (label, map).
    keymaps: fn(Format) -> Vec<(&'static str, KeyMap)>,
    /// The architecture's keys for the file's layer counts: (key → shape at full width, description).
    expected: fn(&BTreeSet<String>) -> Result<ExpectedKeys>,
}

/// `1 + the largest N` of keys `prefix.N.…`, if any.
fn layers(keys: &BTreeSet<String>, prefix: &str) -> Option<usize> {
    keys.iter().filter_map(|k| k.strip_prefix(prefix)?.split('.').next()?.parse::<usize>().ok()).max().map(|n| n + 1)
}

fn requests(meta: &MetaBackend) -> BTreeMap<String, Vec<usize>> {
    meta.requests().into_iter().map(|(k, r)| (k, r.shape)).collect()
}

fn cosmos_expected(keys: &BTreeSet<String>) -> Result<ExpectedKeys> {
    let mut cfg = wamachine_cosmos::Config::libero_2b();
    cfg.num_blocks = layers(keys, "blocks.").unwrap_or(cfg.num_blocks);
    let meta = MetaBackend::new();
    wamachine_cosmos::CosmosDit::new(&cfg, meta.var_builder(DType::F32, &Device::Cpu))?;
    Ok((requests(&meta), format!("{} blocks", cfg.num_blocks)))
}

fn fastwam_expected(keys: &BTreeSet<String>) -> Result<ExpectedKeys> {
    let mut cfg = wamachine_fastwam::Config::libero();
    cfg.video.num_layers = layers(keys, "mot.mixtures.video.blocks.").unwrap_or(cfg.video.num_layers);
    cfg.action.num_layers = layers(keys, "mot.mixtures.action.blocks.").unwrap_or(cfg.action.num_layers);
    let meta = MetaBackend::new();
    wamachine_fastwam::FastWam::new(&cfg, meta.var_builder(DType::F32, &Device::Cpu))?;
    Ok((requests(&meta), format!("{} video + {} action layers", cfg.video.num_layers, cfg.action.num_layers)))
}

fn motus_expected(keys: &BTreeSet<String>) -> Result<ExpectedKeys> {
    let mut cfg = wamachine_motus::Config::robotwin2();
    let n = layers(keys, "video_model.wan_model.blocks.").unwrap_or(cfg.num_layers());
    (cfg.video.num_layers, cfg.action.num_layers, cfg.und.num_layers) = (n, n, n);
    let meta = MetaBackend::new();
    wamachine_motus::Motus::new(&cfg, meta.var_builder(DType::F32, &Device::Cpu))?;
    Ok((requests(&meta), format!("{n} layer groups; the VLM's `vlm_model.*` is checked by loading, not here")))
}

fn vae_expected(cfg: wamachine_vae::Config) -> Result<ExpectedKeys> {
    let meta = MetaBackend::new();
    wamachine_vae::WanVae::new(&cfg, meta.var_builder(DType::F32, &Device::Cpu))?;
    Ok((requests(&meta), "full-size structure".into()))
}

fn architectures() -> Vec<Architecture> {
    vec![
        Architecture {
            id: "cosmos",
            title: "Cosmos Policy DiT",
            keymaps: |_| vec![("KeyMap::cosmos_policy", KeyMap::cosmos_policy())],
            expected: cosmos_expected,
        },
        Architecture {
            id: "fastwam",
            title: "Fast-WAM-IDM (video + action DiT)",
            keymaps: |_| vec![("KeyMap::fastwam", KeyMap::fastwam())],
            expected: fastwam_expected,
        },
        Architecture {
            id: "motus",
            title: "Motus (video / action / und experts)",
            keymaps: |format| {
                let (pattern, reason) = wamachine_motus::VLM_SKIP;
                vec![("wamachine_motus::key_map + VLM skip", wamachine_motus::key_map(format).skip(pattern, reason))]
            },
            expected: motus_expected,
        },
        Architecture {
            id: "vae21",
            title: "Wan2.1 VAE (Cosmos Policy's tokenizer)",
            keymaps: |_| vec![("identity", KeyMap::new())],
            expected: |_| vae_expected(wamachine_vae::Config::wan21()),
        },
        Architecture {
            id: "vae22",
            title: "Wan2.2 VAE (Fast-WAM, Motus)",
            keymaps: |_| vec![("identity", KeyMap::new())],
            expected: |_| vae_expected(wamachine_vae::Config::wan22()),
        },
    ]
}

/// One architecture's comparison with the file.
struct Comparison {
    arch: usize,
    keymap: &'static str,
    description: String,
    score: f64,
    matched: usize,
    expected_len: usize,
    served_len: usize,
    missing: Vec<String>,
    unexpected: Vec<String>,
    /// (key, file shape, full-size shape)
    reshaped: Vec<(String, Vec<usize>, Vec<usize>)>,
    skipped_by_rule: usize,
    aliases: usize,
    served_params: usize,
}

fn compare(path: &PathBuf, arch: usize, a: &Architecture, format: Format) -> Option<Comparison> {
    let mut best: Option<Comparison> = None;
    for (label, keymap) in (a.keymaps)(format) {
        let Ok(ckpt) = Checkpoint::open(path).and_then(|c| c.map(&keymap)) else { continue };
        let served: BTreeMap<String, TensorInfo> =
            ckpt.keys().map(|k| (k.to_string(), ckpt.info(k).expect("listed key").clone())).collect();
        let keys: BTreeSet<String> = served.keys().cloned().collect();
        let Ok((expected, description)) = (a.expected)(&keys) else { continue };
        let matched = keys.iter().filter(|k| expected.contains_key(*k)).count();
        let union = keys.len() + expected.len() - matched;
        let score = if union == 0 { 0.0 } else { matched as f64 / union as f64 };
        let missing = expected.keys().filter(|k| !keys.contains(*k)).cloned().collect();
        let unexpected = keys.iter().filter(|k| !expected.contains_key(*k)).cloned().collect();
        let reshaped = served
            .iter()
            .filter_map(|(k, info)| {
                let want = expected.get(k)?;
                (want != &info.shape).then(|| (k.clone(), info.shape.clone(), want.clone()))
            })
            .collect();
        let skipped_by_rule = ckpt.skipped().iter().filter(|s| !s.reason.starts_with("not a tensor")).count();
        let served_params = served.values().map(|i| i.shape.iter().product::<usize>()).sum();
        let c = Comparison {
            arch,
            keymap: label,
            description,
            score,
            matched,
            expected_len: expected.len(),
            served_len: keys.len(),
            missing,
            unexpected,
            reshaped,
            skipped_by_rule,
            aliases: ckpt.aliases().len(),
            served_params,
        };
        if best.as_ref().is_none_or(|b| c.score > b.score) {
            best = Some(c);
        }
    }
    best
}

fn dtype_name(d: &StoredDtype) -> String {
    match d {
        StoredDtype::Candle(d) => d.as_str().to_string(),
        StoredDtype::Unsupported(s) => format!("{s} (unsupported)"),
    }
}

fn fmt_count(n: usize) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

fn list<T>(items: &[T], limit: usize, show: impl Fn(&T) -> String) {
    let shown = if limit == 0 { items.len() } else { items.len().min(limit) };
    for item in &items[..shown] {
        println!("    {}", show(item));
    }
    if shown < items.len() {
        println!("    … and {} more (--limit 0 lists all)", items.len() - shown);
    }
}

pub fn run(args: InspectArgs) -> Result<ExitCode> {
    let path = resolve(&args.checkpoint)
        .with_context(|| format!("resolving checkpoint `{}` (a file or owner/name[:file])", args.checkpoint))?;
    let raw = Checkpoint::open(&path).with_context(|| format!("inspecting {}", path.display()))?;
    let format = raw.format();
    let format_name = match format {
        Format::Safetensors => "safetensors",
        Format::TorchZip => "torch.save zip (pickle)",
    };
    println!("{} ({format_name})", path.display());

    let infos: Vec<(&str, &TensorInfo)> = raw.keys().map(|k| (k, raw.info(k).expect("listed key"))).collect();
    let params: usize = infos.iter().map(|(_, i)| i.shape.iter().product::<usize>()).sum();
    let mut dtypes: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for (_, i) in &infos {
        let e = dtypes.entry(dtype_name(&i.dtype)).or_default();
        e.0 += 1;
        e.1 += i.shape.iter().product::<usize>();
    }
    if !args.no_keys {
        let width = infos.iter().map(|(k, _)| k.len()).max().unwrap_or(0);
        println!();
        for (k, i) in &infos {
            println!("  {k:<width$}  {:<5}  {:?}", dtype_name(&i.dtype), i.shape);
        }
        for s in raw.skipped() {
            println!("  {:<width$}  (not served: {})", s.key, s.reason);
        }
        println!();
    }
    println!(
        "tensors: {} ({} parameters{})",
        fmt_count(infos.len()),
        fmt_count(params),
        if format == Format::TorchZip { ", shared storages counted once per key" } else { "" }
    );
    let dt: Vec<String> = dtypes
        .iter()
        .map(|(d, (n, p))| format!("{d}: {} tensors, {} parameters", fmt_count(*n), fmt_count(*p)))
        .collect();
    println!("dtypes: {}", dt.join("; "));
    if !raw.skipped().is_empty() {
        println!("non-tensor entries: {}", raw.skipped().len());
    }

    let archs = architectures();
    let mut results: Vec<Comparison> =
        archs.iter().enumerate().filter_map(|(i, a)| compare(&path, i, a, format)).collect();
    results.sort_by(|a, b| b.score.total_cmp(&a.score));
    println!();
    println!("key-set overlap with each architecture (Jaccard, after its key map):");
    for c in &results {
        let a = &archs[c.arch];
        println!(
            "  {:<8} {:>6.1}%  {} of {} model keys present ({})",
            a.id,
            100.0 * c.score,
            c.matched,
            c.expected_len,
            c.description
        );
    }
    let Some(best) = results.first().filter(|c| c.matched > 0) else {
        println!("\nmatch: none — no key of this file belongs to cosmos, fastwam, motus, vae21 or vae22");
        return Ok(ExitCode::FAILURE);
    };
    let a = &archs[best.arch];
    let exact = best.missing.is_empty() && best.unexpected.is_empty();
    println!();
    if exact {
        println!("match: {} — {} ({}), exact key set: {} tensors", a.id, a.title, best.description, best.matched);
    } else if best.score >= 0.5 {
        println!(
            "match: closest is {} — {} ({}): {} missing, {} unexpected",
            a.id,
            a.title,
            best.description,
            best.missing.len(),
            best.unexpected.len()
        );
    } else {
        println!(
            "match: none is close; the closest is {} — {} ({:.1}% overlap): {} missing, {} unexpected",
            a.id,
            a.title,
            100.0 * best.score,
            best.missing.len(),
            best.unexpected.len()
        );
    }
    println!(
        "  key map {}: {} tensors served ({} parameters), {} entries skipped by named rules, {} aliases collapsed",
        best.keymap,
        best.served_len,
        fmt_count(best.served_params),
        best.skipped_by_rule,
        best.aliases
    );
    if best.reshaped.is_empty() {
        println!("  shapes: every present key has its full-size shape");
    } else {
        println!(
            "  shapes: {} of {} present keys differ from the full-size model (a smaller config of the architecture), e.g.",
            best.reshaped.len(),
            best.matched
        );
        list(&best.reshaped, args.limit.clamp(1, 5), |(k, f, w)| format!("{k}: {f:?} in the file, {w:?} at full size"));
    }
    if !best.missing.is_empty() {
        println!("  missing ({}):", best.missing.len());
        list(&best.missing, args.limit, |k| k.clone());
    }
    if !best.unexpected.is_empty() {
        println!("  unexpected ({}):", best.unexpected.len());
        list(&best.unexpected, args.limit, |k| k.clone());
    }
    Ok(if exact { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}
