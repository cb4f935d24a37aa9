//! The golden rows of `tests/golden/cosmos` (official code, CPU, float32) through `verify`.

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::MetaBackend;
use wamachine_core::golden::{Golden, Report, Status, Tolerances};
use wamachine_cosmos::{Config, CosmosDit, RopeBuffers};

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/cosmos");

/// The recorded inputs `verify` feeds (fps: accepted by the official net, without effect).
const INPUTS: [&str; 14] = [
    "den.in.crossattn_emb",
    "den.in.fps",
    "den.in.gt_frames",
    "den.in.padding_mask",
    "den.in.proprio",
    "den.in.sigma",
    "den.in.xt",
    "dit.in.condition_mask",
    "dit.in.crossattn_emb",
    "dit.in.fps",
    "dit.in.padding_mask",
    "dit.in.timesteps",
    "dit.in.x",
    "inject.action_chunk",
];

#[test]
fn verify_passes_every_row() {
    let golden = Golden::open(GOLDEN).unwrap();
    let mut report = Report::new(&golden, Tolerances::default());
    wamachine_cosmos::verify(&golden, &mut report).unwrap();
    println!("{report}");
    for group in ["dit.", "h.", "den.", "smp.", "inject.", "readout."] {
        let (name, e, m) = report.worst_where(|n| n.starts_with(group)).unwrap();
        println!("worst {group}* rel_l2 {e:.3e} ({name}, max_abs {m:.3e})");
    }
    assert_eq!(report.count(Status::Failed), 0, "{report}");
    let inputs: Vec<&str> = report.rows().filter(|(_, r)| r.status == Status::Input).map(|(n, _)| n).collect();
    assert_eq!(inputs, INPUTS);
    assert!(report.success(true), "strict: every row is checked or an input");
}

/// `den.in.gt_frames` frame 1 is the official injection of `den.in.proprio` (spec §6).
#[test]
fn proprio_injection_reproduces_the_clean_latents() {
    let golden = Golden::open(GOLDEN).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let gt = golden.tensor("den.in.gt_frames").unwrap();
    let frame = cfg.layout.proprio_frame.unwrap();
    let injected = cfg.layout.inject(gt, frame, golden.tensor("den.in.proprio").unwrap()).unwrap();
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(flat(&injected), flat(gt));
}

fn full_size_constants() -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(format!("{GOLDEN}/full_size_constants.safetensors"), &Device::Cpu).unwrap()
}

fn max_rel(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| ((x - y).abs() / y.abs().max(1e-30)) as f64).fold(0.0, f64::max)
}

/// Full-size RoPE frequencies (t 22, h 21, w 21 per token axis) with float32 and with
/// bf16-rounded exponent buffers, against `full_size_constants.safetensors`.
#[test]
fn full_size_rope_frequencies_in_both_buffer_precisions() {
    let consts = full_size_constants();
    for (buffers, suffix) in [(RopeBuffers::F32, "fp32buf"), (RopeBuffers::Bf16, "bf16buf")] {
        let cfg = Config { rope_buffers: buffers, ..Config::libero_2b() };
        let dit = CosmosDit::new(&cfg, MetaBackend::new().var_builder(DType::F32, &Device::Cpu)).unwrap();
        // token (t, h, w) = (1, 1, 1) of a 2×2×2 grid has angle = frequency on every axis
        let row = dit.rope_table((2, 2, 2)).unwrap().angles().get(7).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(row.len(), 64);
        let mut offset = 0;
        for (axis, n) in [("t", 22), ("h", 21), ("w", 21)] {
            let want = consts[&format!("rope.freqs_{axis}.{suffix}")].to_vec1::<f32>().unwrap();
            assert_eq!(want.len(), n);
            let err = max_rel(&row[offset..offset + n], &want);
            assert!(err < 1e-6, "{axis} {suffix}: max rel err {err:e}");
            offset += n;
        }
    }
    // the bf16 rounding moves the frequencies by up to ~2% (spec §3.6)
    let (a, b) = (
        consts["rope.freqs_h.fp32buf"].to_vec1::<f32>().unwrap(),
        consts["rope.freqs_h.bf16buf"].to_vec1::<f32>().unwrap(),
    );
    assert!(max_rel(&b, &a) > 1e-3);
}

/// The denoiser's per-frame time input for the full-size 5-step schedule: `t = σ/(1+σ)` of the
/// f32 σ, and its bf16 rounding as the bf16 net sees it (`t_5step`, `t_5step_bf16`).
#[test]
fn full_size_time_inputs() {
    let consts = full_size_constants();
    let sigmas = consts["sigmas_5step"].to_vec1::<f64>().unwrap();
    let t64 = consts["t_5step"].to_vec1::<f64>().unwrap();
    let t_bf16 = consts["t_5step_bf16"].to_vec1::<f32>().unwrap();
    let cfg = Config::libero_2b();
    let ours = cfg.sampler.karras().schedule().unwrap();
    for (k, s) in sigmas.iter().enumerate() {
        assert!((ours.sigma(k).unwrap() - s).abs() <= 1e-12 * s, "sigma {k}");
    }
    let d = &Device::Cpu;
    let mut layout = cfg.layout.clone();
    layout.latent_height = 4;
    layout.latent_width = 4;
    let small = Config {
        model_channels: 24,
        num_heads: 2,
        num_blocks: 1,
        adaln_lora_dim: 4,
        crossattn_emb_channels: 8,
        layout,
        ..cfg
    };
    let den = wamachine_cosmos::Denoiser::new(
        CosmosDit::new(&small, wamachine_core::checkpoint::RandomBackend::new(1).var_builder(DType::F32, d)).unwrap(),
    );
    let g = Tensor::zeros(small.layout.latent_shape(&small, 1), DType::F32, d).unwrap();
    let cond = den.prepare(&Tensor::zeros((1, 2, 8), DType::F32, d).unwrap(), &g, None).unwrap();
    for (k, s) in sigmas.iter().enumerate() {
        let noisy = wamachine_cosmos::NoisyLatent::new(g.clone(), *s).unwrap();
        let tau = den.precondition(&noisy, &cond).unwrap().0.timesteps.to_vec2::<f32>().unwrap()[0].clone();
        assert_eq!(&tau[..4], &[0.0; 4], "conditioning frames");
        let t = tau[8];
        assert!((t as f64 - t64[k]).abs() < 1e-7, "t_{k}: {t} vs {}", t64[k]);
        assert_eq!(half_round(t), t_bf16[k], "bf16 t_{k}");
    }
}

fn half_round(x: f32) -> f32 {
    Tensor::new(&[x], &Device::Cpu)
        .unwrap()
        .to_dtype(DType::BF16)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0]
}
