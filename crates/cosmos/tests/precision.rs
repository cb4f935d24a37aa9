//! The bf16 path (official precision table, spec §3.6) against the float32 goldens, at the
//! README's bf16 tolerance (3e-2 relative on h.*, dit.out, den.out.x0, smp.out).

use candle_core::{DType, Device, Tensor};
use wamachine_core::golden::{compare, Golden};
use wamachine_core::{SplitDit, Stream};
use wamachine_cosmos::{sampler, Config, CosmosDit, Denoiser, DitInput, NoisyLatent};

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/cosmos");
const BF16_TOL: f64 = 3e-2;

#[test]
fn bf16_path_stays_within_the_bf16_tolerance() {
    let golden = Golden::open(GOLDEN).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let dev = &Device::Cpu;
    let dit = CosmosDit::load(&cfg, format!("{}/checkpoint.pt", GOLDEN), DType::BF16, dev).unwrap();
    assert_eq!(dit.dtype(), DType::BF16);
    let t = |n: &str| golden.tensor(n).unwrap().clone();
    let mut worst = Vec::new();
    let mut check = |name: &str, got: &Tensor| {
        let (_, rel) = compare(&got.to_dtype(DType::F32).unwrap(), golden.tensor(name).unwrap()).unwrap();
        worst.push((name.to_string(), rel));
        assert!(rel < BF16_TOL, "{name}: rel {rel:e}");
    };

    let cond =
        dit.prepare(&t("dit.in.crossattn_emb"), &t("dit.in.condition_mask"), Some(&t("dit.in.padding_mask"))).unwrap();
    let (mut h, ctx) = dit.embed(&DitInput { x: t("dit.in.x"), timesteps: t("dit.in.timesteps") }, &cond).unwrap();
    assert_eq!(h.get(Stream::Joint).unwrap().dtype(), DType::BF16);
    check("h.0", h.get(Stream::Joint).unwrap());
    for l in 0..dit.num_layers() {
        h = dit.blocks(h, l..l + 1, &ctx, &cond).unwrap();
        check(&format!("h.{}", l + 1), h.get(Stream::Joint).unwrap());
    }
    let out = dit.output(h, &ctx, &cond).unwrap();
    assert_eq!(out.dtype(), DType::F32);
    check("dit.out", &out);

    let den = Denoiser::new(dit);
    let pcond =
        den.prepare(&t("den.in.crossattn_emb"), &t("den.in.gt_frames"), Some(&t("den.in.padding_mask"))).unwrap();
    check("den.out.x0", &den.denoise(&NoisyLatent { x: t("den.in.xt"), sigma: t("den.in.sigma") }, &pcond).unwrap());
    let solver = sampler::solver(&cfg.sampler).unwrap();
    check("smp.out", &sampler::sample(&den, &pcond, &solver, &t("smp.in.eps")).unwrap());
    println!("bf16 vs f32 golden (L2-relative): {worst:?}");
}
