//! The layer-split contract: head / probe / middle / tail back to back equal one
//! `blocks(0..L)` call and the monolithic forward, bit for bit, for every valid split.

mod common;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::RandomBackend;
use wamachine_core::golden::Golden;
use wamachine_core::{LayerSplit, Segment, SplitDit, Stream};
use wamachine_cosmos::{Config, CosmosDit, Denoiser, DitInput, NoisyLatent};

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

/// Every split `0 < q < s < e < L`.
fn all_splits(l: usize) -> Vec<LayerSplit> {
    let mut out = Vec::new();
    for q in 1..l {
        for s in q + 1..l {
            for e in s + 1..l {
                out.push(LayerSplit::new(q, s, e, l).unwrap());
            }
        }
    }
    out
}

fn assert_segments_exact<M: SplitDit<Output = Tensor>>(model: &M, input: &M::Input, cond: &M::Condition) {
    let l = model.num_layers();
    let reference = bits(&model.forward(input, cond).unwrap());
    let (h0, ctx) = model.embed(input, cond).unwrap();
    let full = model.blocks(h0.clone(), 0..l, &ctx, cond).unwrap();
    assert_eq!(bits(&model.output(full.clone(), &ctx, cond).unwrap()), reference, "blocks(0..L) vs forward");
    let splits = all_splits(l);
    assert!(!splits.is_empty());
    for split in splits {
        let mut h = h0.clone();
        for seg in Segment::ALL {
            h = model.blocks(h, split.range(seg), &ctx, cond).unwrap();
        }
        assert_eq!(bits(h.get(Stream::Joint).unwrap()), bits(full.get(Stream::Joint).unwrap()), "{split}");
        assert_eq!(bits(&model.output(h, &ctx, cond).unwrap()), reference, "{split}");
    }
    // an empty range is the identity; a range past L is an error
    let same = model.blocks(h0.clone(), 2..2, &ctx, cond).unwrap();
    assert_eq!(bits(same.get(Stream::Joint).unwrap()), bits(h0.get(Stream::Joint).unwrap()));
    assert!(model.blocks(h0, 0..l + 1, &ctx, cond).is_err());
}

#[test]
fn golden_model_segments() {
    let golden = Golden::open(common::GOLDEN).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let dit = CosmosDit::load(&cfg, format!("{}/checkpoint.pt", common::GOLDEN), DType::F32, &Device::Cpu).unwrap();
    let t = |n: &str| golden.tensor(n).unwrap().clone();
    let cond =
        dit.prepare(&t("dit.in.crossattn_emb"), &t("dit.in.condition_mask"), Some(&t("dit.in.padding_mask"))).unwrap();
    assert_segments_exact(&dit, &DitInput { x: t("dit.in.x"), timesteps: t("dit.in.timesteps") }, &cond);

    // the denoiser's split form equals precondition → DiT → finish
    let den = Denoiser::new(dit);
    let pcond =
        den.prepare(&t("den.in.crossattn_emb"), &t("den.in.gt_frames"), Some(&t("den.in.padding_mask"))).unwrap();
    let noisy = NoisyLatent { x: t("den.in.xt"), sigma: t("den.in.sigma") };
    assert_segments_exact(&den, &noisy, &pcond);
    let (input, pre) = den.precondition(&noisy, &pcond).unwrap();
    let f = den.dit().forward(&input, pcond.dit()).unwrap();
    assert_eq!(bits(&den.finish(&f, &pre, &pcond).unwrap()), bits(&den.denoise(&noisy, &pcond).unwrap()));
}

#[test]
fn other_config_segments() {
    let cfg = Config::from_golden_json(&common::other_golden_json()).unwrap();
    let d = &Device::Cpu;
    let dit = CosmosDit::new(&cfg, RandomBackend::new(11).var_builder(DType::F32, d)).unwrap();
    let den = Denoiser::new(dit);
    let shape = cfg.layout.latent_shape(&cfg, 2);
    let g = Tensor::randn(0f32, 1., shape, d).unwrap();
    let text = Tensor::randn(0f32, 1., (2, 5, cfg.crossattn_emb_channels), d).unwrap();
    let cond = den.prepare(&text, &g, None).unwrap();
    let noisy = NoisyLatent::new((Tensor::randn(0f32, 1., shape, d).unwrap() * 20.0).unwrap(), 20.97).unwrap();
    assert_segments_exact(&den, &noisy, &cond);
}
