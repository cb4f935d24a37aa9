//! A second small configuration of the architecture (30 layers, video A ≠ D, other heads, widths,
//! latent and chunk sizes, sampler), given as a golden-style `config.json` and built with seeded
//! random weights: shapes, parameter count, the layer split of the profile, first-frame causality,
//! the head/unpatchify layout and an end-to-end replan.

mod common;

use candle_core::{DType, Device, IndexOp, Tensor};
use common::{bits, check_segments, GOLDEN};
use wamachine_core::checkpoint::{MetaBackend, RandomBackend};
use wamachine_core::{LayerSplit, SplitDit, Stream};
use wamachine_fastwam::idm::replan;
use wamachine_fastwam::{ActionConfig, Config, FastWam, SamplerConfig, Sizes, StepInput, VideoConfig};
use wamachine_solver::{SchedulePrecision, SeededNoise};

fn small() -> Config {
    Config {
        video: VideoConfig {
            num_layers: 30,
            hidden_dim: 48,
            num_heads: 3,
            head_dim: 24,
            ffn_dim: 80,
            freq_dim: 16,
            text_dim: 20,
            in_dim: 8,
            out_dim: 8,
            patch_size: [1, 2, 2],
            eps: 1e-6,
        },
        action: ActionConfig {
            num_layers: 30,
            hidden_dim: 40,
            num_heads: 3,
            head_dim: 24,
            ffn_dim: 56,
            freq_dim: 8,
            text_dim: 20,
            action_dim: 5,
            eps: 1e-6,
        },
        proprio_dim: 3,
        sampler: SamplerConfig { num_inference_steps: 4, video_shift: 3.0, action_shift: 2.0 },
        sizes: Sizes { latent_frames: 2, latent_height: 6, latent_width: 4, action_horizon: 5, text_len: 3 },
    }
}

/// The golden `config.json` rewritten for [`small`].
fn small_json() -> serde_json::Value {
    let text = std::fs::read_to_string(format!("{GOLDEN}/config.json")).unwrap();
    let mut j: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (k, v) in [
        ("num_layers", 30),
        ("hidden_dim", 48),
        ("num_heads", 3),
        ("attn_head_dim", 24),
        ("ffn_dim", 80),
        ("freq_dim", 16),
        ("text_dim", 20),
        ("in_dim", 8),
        ("out_dim", 8),
    ] {
        j["video_dit_config"][k] = v.into();
    }
    for (k, v) in [
        ("num_layers", 30),
        ("hidden_dim", 40),
        ("num_heads", 3),
        ("attn_head_dim", 24),
        ("ffn_dim", 56),
        ("freq_dim", 8),
        ("text_dim", 20),
        ("action_dim", 5),
    ] {
        j["action_dit_config"][k] = v.into();
    }
    j["fastwam"]["text_dim"] = 20.into();
    j["fastwam"]["proprio_dim"] = 3.into();
    j["fastwam"]["num_inference_steps"] = 4.into();
    j["fastwam"]["video_infer_shift"] = 3.0.into();
    j["fastwam"]["action_infer_shift"] = 2.0.into();
    j["inputs"]["action_horizon"] = 5.into();
    j["inputs"]["text_len"] = 3.into();
    j["derived"]["latent_shape"] = serde_json::json!([1, 8, 2, 6, 4]);
    j
}

/// Parameter count from the shapes of spec §7.3, for any config.
fn expected_params(cfg: &Config) -> (usize, usize, usize) {
    let block = |d: usize, a: usize, f: usize| {
        6 * d + 2 * (3 * (a * d + a) + d * a + d + 2 * a) + 2 * d + (f * d + f + d * f + d)
    };
    let mlps = |d: usize, text: usize, freq: usize| {
        (d * text + d + d * d + d) + (d * freq + d + d * d + d) + (6 * d * d + 6 * d)
    };
    let v = &cfg.video;
    let (d, vol) = (v.hidden_dim, v.patch_volume());
    let video = d * v.in_dim * vol
        + d
        + mlps(d, v.text_dim, v.freq_dim)
        + v.num_layers * block(d, v.attn_dim(), v.ffn_dim)
        + 2 * d
        + v.out_dim * vol * d
        + v.out_dim * vol;
    let a = &cfg.action;
    let da = a.hidden_dim;
    let action = da * a.action_dim
        + da
        + mlps(da, a.text_dim, a.freq_dim)
        + a.num_layers * block(da, a.attn_dim(), a.ffn_dim)
        + a.action_dim * da
        + a.action_dim;
    (video, action, cfg.video.text_dim * cfg.proprio_dim + cfg.video.text_dim)
}

fn model(dtype: DType) -> FastWam {
    FastWam::new(&small(), RandomBackend::new(7).var_builder(dtype, &Device::Cpu)).unwrap()
}

struct Inputs {
    context: Tensor,
    first: Tensor,
    video_noise: Tensor,
    action_noise: Tensor,
}

fn inputs(m: &FastWam) -> Inputs {
    let dev = &Device::Cpu;
    let mut rng = SeededNoise::new(11);
    let text = rng.standard_normal((1, 3, 20), dev).unwrap();
    let proprio = rng.standard_normal((1, 3), dev).unwrap();
    Inputs {
        context: m.context(&text, &proprio).unwrap(),
        first: rng.standard_normal((1, 8, 1, 6, 4), dev).unwrap(),
        video_noise: rng.standard_normal((1, 8, 2, 6, 4), dev).unwrap(),
        action_noise: rng.standard_normal((1, 5, 5), dev).unwrap(),
    }
}

fn rel(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    let n = b.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    (d / n).sqrt()
}

#[test]
fn config_json_and_parameter_count() {
    let cfg = Config::from_golden_json(&small_json()).unwrap();
    assert_eq!(cfg, small());
    let meta = MetaBackend::new();
    FastWam::new(&cfg, meta.var_builder(DType::F32, &Device::Cpu)).unwrap();
    let reqs = meta.requests();
    let count =
        |prefix: &str| reqs.iter().filter(|(k, _)| k.starts_with(prefix)).map(|(_, r)| r.elem_count()).sum::<usize>();
    let (video, action, proprio) = expected_params(&cfg);
    assert_eq!(count("mot.mixtures.video."), video);
    assert_eq!(count("mot.mixtures.action."), action);
    assert_eq!(count("proprio_encoder."), proprio);
    assert_eq!(reqs.len(), 15 + 27 * 30 + 14 + 27 * 30 + 2);
    // the golden model's own count (config.json `derived`)
    let golden = Config::from_golden_json(
        &serde_json::from_str(&std::fs::read_to_string(format!("{GOLDEN}/config.json")).unwrap()).unwrap(),
    )
    .unwrap();
    assert_eq!(expected_params(&golden), (265984, 114343, 432));
}

#[test]
fn profile_split_is_bit_identical_per_branch() {
    let m = model(DType::F32);
    let x = inputs(&m);
    let split = LayerSplit::new(2, 4, 26, 30).unwrap();
    let vcond = m.video_condition(&x.context, (2, 6, 4)).unwrap();
    check_segments(m.video(), &StepInput { latent: x.video_noise.clone(), t: 750.0 }, &vcond, split, Stream::Video);
    let cache = m.prefill(&x.video_noise, &vcond).unwrap();
    assert_eq!((cache.num_layers(), cache.tokens().unwrap()), (30, 12));
    assert_eq!(cache.size_in_bytes(), 30 * 2 * 12 * 72 * 4);
    let host = cache.to(&Device::Cpu, DType::BF16).unwrap();
    assert_eq!(host.layers()[3].k.dtype(), DType::BF16);
    let acond = m.action_condition(&x.context, cache).unwrap();
    check_segments(m.action(), &StepInput { latent: x.action_noise.clone(), t: 500.0 }, &acond, split, Stream::Action);
    // a cache of the wrong depth is rejected
    let short = wamachine_fastwam::PrefillCache::new(acond.prefill().layers()[..29].to_vec());
    assert!(acond.clone().with_prefill(short).unwrap_err().to_string().contains("29 layers"));
}

#[test]
fn frame_zero_never_sees_the_noisy_frames() {
    // spec §4.1: with the first-frame-causal mask and t = 0 on frame 0, its hidden states and
    // its prefill keys/values do not depend on frames 1..
    let m = model(DType::F32);
    let x = inputs(&m);
    let vcond = m.video_condition(&x.context, (2, 6, 4)).unwrap();
    let other = x.video_noise.narrow(2, 1, 1).unwrap().affine(3.0, -1.0).unwrap();
    let y = Tensor::cat(&[&x.video_noise.narrow(2, 0, 1).unwrap(), &other], 2).unwrap();
    let (ha, step_a) = m.video().embed(&StepInput { latent: x.video_noise.clone(), t: 600.0 }, &vcond).unwrap();
    let (hb, step_b) = m.video().embed(&StepInput { latent: y.clone(), t: 600.0 }, &vcond).unwrap();
    let ha = m.video().blocks(ha, 0..30, &step_a, &vcond).unwrap();
    let hb = m.video().blocks(hb, 0..30, &step_b, &vcond).unwrap();
    let frame0 = |h: &wamachine_core::Hidden| h.get(Stream::Video).unwrap().narrow(1, 0, 6).unwrap();
    assert!(rel(&frame0(&ha), &frame0(&hb)) < 1e-6);
    let rest = |h: &wamachine_core::Hidden| h.get(Stream::Video).unwrap().narrow(1, 6, 6).unwrap();
    assert!(rel(&rest(&ha), &rest(&hb)) > 1e-2);
    let (ca, cb) = (m.prefill(&x.video_noise, &vcond).unwrap(), m.prefill(&y, &vcond).unwrap());
    for l in [0, 17, 29] {
        let k = |c: &wamachine_fastwam::PrefillCache| c.layers()[l].k.narrow(2, 0, 6).unwrap();
        assert!(rel(&k(&ca), &k(&cb)) < 1e-6, "layer {l}");
    }
}

#[test]
fn output_unpatchifies_the_head_channel_fastest() {
    // spec §4.1: out[c, f, 2i + y, 2j + z] = o[token(f, i, j), (y·2 + z)·C + c]
    let m = model(DType::F32);
    let x = inputs(&m);
    let vcond = m.video_condition(&x.context, (2, 6, 4)).unwrap();
    let (h, step) = m.video().embed(&StepInput { latent: x.video_noise.clone(), t: 250.0 }, &vcond).unwrap();
    let h = m.video().blocks(h, 0..30, &step, &vcond).unwrap();
    let o = m.video().head_tokens(&h, &step).unwrap().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
    let out = m.video().output(h, &step, &vcond).unwrap();
    assert_eq!(out.dims(), &[1, 8, 2, 6, 4]);
    let out = out.squeeze(0).unwrap();
    let (gh, gw) = (3, 2);
    for (c, f, r, col) in [(0, 0, 0, 0), (7, 1, 5, 3), (3, 1, 2, 1), (5, 0, 4, 2)] {
        let (i, y, j, z) = (r / 2, r % 2, col / 2, col % 2);
        let token = (f * gh + i) * gw + j;
        let want = o[token][(y * 2 + z) * 8 + c];
        assert_eq!(out.i((c, f, r, col)).unwrap().to_scalar::<f32>().unwrap(), want);
    }
}

#[test]
fn replan_end_to_end_and_bf16_path() {
    let m = model(DType::F32);
    let x = inputs(&m);
    let r = replan(&m, &x.context, &x.first, &x.video_noise, &x.action_noise, SchedulePrecision::F32).unwrap();
    assert_eq!(r.video.dims(), &[1, 8, 2, 6, 4]);
    assert_eq!(r.actions.dims(), &[1, 5, 5]);
    assert_eq!(r.prefill.num_layers(), 30);
    assert_eq!(bits(&r.video.narrow(2, 0, 1).unwrap()), bits(&x.first), "frame 0 is the observation");
    assert!(r.actions.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().is_finite());

    // the bf16 speed path (the same weights rounded to bf16) stays close to f32: one forward
    // of each branch, and the whole replan under the same schedule
    let mb = model(DType::BF16);
    let xb = inputs(&mb);
    let vb = mb.video_condition(&xb.context, (2, 6, 4)).unwrap();
    let vf = m.video_condition(&x.context, (2, 6, 4)).unwrap();
    let step = |c: &Tensor| StepInput { latent: c.clone(), t: 882.3529 };
    let ev1 = rel(
        &mb.video().forward(&step(&x.video_noise), &vb).unwrap(),
        &m.video().forward(&step(&x.video_noise), &vf).unwrap(),
    );
    let ab = mb.action_condition(&xb.context, mb.prefill(&r.video, &vb).unwrap()).unwrap();
    let af = m.action_condition(&x.context, m.prefill(&r.video, &vf).unwrap()).unwrap();
    assert_eq!(ab.prefill().layers()[0].k.dtype(), DType::BF16);
    let ea1 = rel(
        &mb.action().forward(&step(&x.action_noise), &ab).unwrap(),
        &m.action().forward(&step(&x.action_noise), &af).unwrap(),
    );
    let rb = replan(&mb, &xb.context, &xb.first, &xb.video_noise, &xb.action_noise, SchedulePrecision::F32).unwrap();
    assert_eq!(rb.video.dtype(), DType::F32);
    let (ev, ea) = (rel(&rb.video, &r.video), rel(&rb.actions, &r.actions));
    println!("bf16 vs f32: video forward {ev1:.3e}, action forward {ea1:.3e}; replan video {ev:.3e}, actions {ea:.3e}");
    assert!(ev1 < 3e-2 && ea1 < 3e-2 && ev < 2e-2 && ea < 3e-2, "{ev1} {ea1} {ev} {ea}");
    // the official bf16 schedule (t_k, Δ_k rounded to bf16) runs too
    let rb16 =
        replan(&mb, &xb.context, &xb.first, &xb.video_noise, &xb.action_noise, SchedulePrecision::Bf16Inputs).unwrap();
    assert!(rel(&rb16.actions, &r.actions).is_finite());
}
