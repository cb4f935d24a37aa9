//! Small configs of both architectures (other widths, mults, z_dim, res-block counts, one
//! temporal downsample) with seeded random weights: shapes, causality, batching and the
//! reduced-precision path.

use candle_core::{DType, Device, IndexOp, Tensor};
use wamachine_core::checkpoint::RandomBackend;
use wamachine_core::golden::compare;
use wamachine_vae::{Config, Trace, Version, WanVae};

fn wan21_small() -> Config {
    Config {
        version: Version::Wan21,
        dim: 4,
        dec_dim: 4,
        z_dim: 3,
        dim_mult: vec![1, 2, 3],
        num_res_blocks: 3,
        temporal_downsample: vec![true, false],
        latent_mean: vec![0.1, -0.2, 0.3],
        latent_std: vec![0.5, 1.5, 2.0],
    }
}

fn wan22_small() -> Config {
    let json = serde_json::json!({
        "vae": "wan/modules/vae2_2.py",
        "constructor": {"dim": 4, "dec_dim": 6, "z_dim": 5, "dim_mult": [1, 2, 2], "num_res_blocks": 1,
                        "attn_scales": [], "temperal_downsample": [true, true], "dropout": 0.0},
        "latent_mean": [0.0, 0.1, -0.1, 0.2, -0.2], "latent_std": [1.0, 0.5, 2.0, 0.8, 1.2]
    });
    Config::from_golden_json(&json).unwrap()
}

fn model(cfg: &Config, dtype: DType) -> WanVae {
    WanVae::new(cfg, RandomBackend::new(7).var_builder(dtype, &Device::Cpu)).unwrap()
}

/// A video in [−1, 1] from a fixed xorshift stream.
fn video(b: usize, t: usize, h: usize, w: usize, seed: u64) -> Tensor {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let n = b * 3 * t * h * w;
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, (b, 3, t, h, w), &Device::Cpu).unwrap()
}

fn rel(a: &Tensor, b: &Tensor) -> f64 {
    compare(a, b).unwrap().1
}

fn configs() -> [(Config, usize, usize); 2] {
    // (config, H, W): 2 spatial stages (stride 4) and 16 / patch 2 + 2 stages (stride 8)
    [(wan21_small(), 8, 12), (wan22_small(), 16, 8)]
}

#[test]
fn shapes_of_encode_and_decode() {
    for (cfg, h, w) in configs() {
        let vae = model(&cfg, DType::F32);
        let s = cfg.spatial_stride();
        let x = video(1, 9, h, w, 1);
        let z = vae.encode(&x).unwrap();
        let [zc, zt, zh, zw] = cfg.latent_shape(9, h, w);
        assert_eq!(z.dims(), &[1, zc, zt, zh, zw], "{:?}", cfg.version);
        assert_eq!((zt, zh, zw), (1 + 8 / cfg.temporal_stride(), h / s, w / s));
        // decode ∘ encode gives back the video's shape, in [−1, 1]
        let y = vae.decode(&z).unwrap();
        assert_eq!(y.dims(), x.dims());
        let m = y.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(m <= 1.0);
        // every stage is recorded; one frame encodes to one latent frame
        let mut trace = Trace::new();
        vae.encode_traced(&x.i((.., .., 0..1)).unwrap(), &mut trace).unwrap();
        assert_eq!(trace.get("z").unwrap().dims(), &[1, zc, 1, zh, zw]);
        let stages = 1 + 3 + 1 + 4; // conv1, middle, head; moments, mu, logvar, z
        let down = match cfg.version {
            Version::Wan21 => cfg.dim_mult.len() * cfg.num_res_blocks + cfg.dim_mult.len() - 1,
            Version::Wan22 => cfg.dim_mult.len() + 1, // levels + patchify
        };
        assert_eq!(trace.iter().count(), stages + down);
        // bad inputs are refused with the expected shape in the message
        let err = vae.encode(&video(1, 8, h, w, 2)).err().unwrap().to_string();
        assert!(err.contains("1 + 4k"), "{err}");
        assert!(vae.encode(&video(1, 5, h + s / 2, w, 2)).is_err());
        assert!(vae.decode(&z.narrow(1, 0, zc - 1).unwrap()).is_err());
    }
}

#[test]
fn encode_is_causal() {
    for (cfg, h, w) in configs() {
        let vae = model(&cfg, DType::F32);
        let x = video(1, 9, h, w, 3);
        let z = vae.encode(&x).unwrap();
        // frame 0 alone gives latent frame 0
        let z0 = vae.encode(&x.i((.., .., 0..1)).unwrap()).unwrap();
        let e = rel(&z0, &z.i((.., .., 0..1)).unwrap());
        assert!(e < 1e-5, "{:?}: frame 0 rel {e:.3e}", cfg.version);
        // later frames do not change latent frame 0 at all (same shapes, so bit-equal)
        let other = Tensor::cat(&[x.i((.., .., 0..1)).unwrap(), video(1, 8, h, w, 4)], 2).unwrap();
        let z_other = vae.encode(&other).unwrap();
        assert_eq!(compare(&z_other.i((.., .., 0..1)).unwrap(), &z.i((.., .., 0..1)).unwrap()).unwrap().0, 0.0);
        assert!(rel(&z_other, &z) > 1e-2, "the other frames do matter");
        // the first 5 frames give the first 1 + 4/s_t latent frames
        let n = 1 + 4 / cfg.temporal_stride();
        let z5 = vae.encode(&x.i((.., .., 0..5)).unwrap()).unwrap();
        let e = rel(&z5, &z.i((.., .., 0..n)).unwrap());
        assert!(e < 1e-5, "{:?}: prefix rel {e:.3e}", cfg.version);
    }
}

#[test]
fn decode_is_causal() {
    for (cfg, h, w) in configs() {
        let vae = model(&cfg, DType::F32);
        let z = vae.encode(&video(1, 9, h, w, 5)).unwrap();
        let y = vae.decode(&z).unwrap();
        let st = cfg.temporal_stride();
        for j in 1..z.dim(2).unwrap() {
            let yj = vae.decode(&z.i((.., .., 0..j)).unwrap()).unwrap();
            let frames = 1 + st * (j - 1);
            assert_eq!(yj.dim(2).unwrap(), frames);
            let e = rel(&yj, &y.i((.., .., 0..frames)).unwrap());
            assert!(e < 1e-5, "{:?}: first {j} latent frames rel {e:.3e}", cfg.version);
        }
    }
}

#[test]
fn batch_entries_are_independent() {
    for (cfg, h, w) in configs() {
        let vae = model(&cfg, DType::F32);
        let (a, b) = (video(1, 5, h, w, 6), video(1, 5, h, w, 7));
        let z = vae.encode(&Tensor::cat(&[&a, &b], 0).unwrap()).unwrap();
        assert!(rel(&z.i(1..2).unwrap(), &vae.encode(&b).unwrap()) < 1e-5);
        let y = vae.decode(&z).unwrap();
        assert!(rel(&y.i(0..1).unwrap(), &vae.decode(&z.i(0..1).unwrap()).unwrap()) < 1e-5);
    }
}

/// The half-precision path (weights and convolutions in 16 bits, norms / softmax / latent
/// normalisation in f32) tracks the f32 reference. candle's CPU matmul has no bf16, so the
/// CPU test runs the same code in f16; on CUDA the speed path is bf16.
#[test]
fn half_precision_tracks_f32() {
    for (cfg, h, w) in configs() {
        let x = video(1, 5, h, w, 8);
        let (full, half) = (model(&cfg, DType::F32), model(&cfg, DType::F16));
        let (z32, z16) = (full.encode(&x).unwrap(), half.encode(&x).unwrap());
        assert_eq!(z16.dtype(), DType::F32);
        let e = rel(&z16, &z32);
        let y = rel(&half.decode(&z32).unwrap(), &full.decode(&z32).unwrap());
        println!("{:?}: f16 vs f32 encode rel {e:.2e}, decode rel {y:.2e}", cfg.version);
        assert!(e < 1e-2 && y < 1e-2);
    }
}

/// `encode_prefix` of the first frames, then `encode_resume` over the rest (once or twice),
/// gives the latents of the whole encode: the prefix's and the resumed ones.
#[test]
fn resumed_encode_equals_the_whole_encode() {
    for (cfg, h, w) in configs() {
        let vae = model(&cfg, DType::F32);
        let st = cfg.temporal_stride();
        let latents = |frames: usize| 1 + (frames - 1) / st;
        for b in [1, 2] {
            let x = video(b, 13, h, w, 9);
            let whole = vae.encode(&x).unwrap();
            for prefix in [1, 5] {
                let (z0, state) = vae.encode_prefix(&x.i((.., .., 0..prefix)).unwrap()).unwrap();
                assert_eq!(state.frames(), prefix);
                let (z1, state) = vae.encode_resume(&state, &x.i((.., .., prefix..9)).unwrap()).unwrap();
                let (z2, state) = vae.encode_resume(&state, &x.i((.., .., 9..13)).unwrap()).unwrap();
                assert_eq!(state.frames(), 13);
                let (n0, n1) = (latents(prefix), latents(9));
                let e0 = rel(&z0, &whole.i((.., .., 0..n0)).unwrap());
                let e1 = rel(&z1, &whole.i((.., .., n0..n1)).unwrap());
                let e2 = rel(&z2, &whole.i((.., .., n1..)).unwrap());
                // the 9-frame encode is the first 9 frames' latents of the 13-frame one
                let e9 =
                    rel(&Tensor::cat(&[&z0, &z1], 2).unwrap(), &vae.encode(&x.i((.., .., 0..9)).unwrap()).unwrap());
                println!(
                    "{:?} B {b} prefix {prefix}: rel prefix {e0:.2e}, 1st resume {e1:.2e}, 2nd {e2:.2e}, 0..9 {e9:.2e}",
                    cfg.version
                );
                assert!(e0.max(e1).max(e2).max(e9) <= 1e-6, "{:?} B {b} prefix {prefix}", cfg.version);
            }
        }
    }
}

#[test]
fn resume_refuses_bad_inputs() {
    let [(cfg21, h, w), (cfg22, h22, w22)] = configs();
    let vae = model(&cfg21, DType::F32);
    let s = cfg21.spatial_stride();
    let err = |r: candle_core::Result<(Tensor, wamachine_vae::EncodeState)>| r.err().unwrap().to_string();
    let e = err(vae.encode_prefix(&video(1, 4, h, w, 1)));
    assert!(e.contains("encode_prefix") && e.contains("1 + 4k"), "{e}");
    let (_, state) = vae.encode_prefix(&video(1, 5, h, w, 1)).unwrap();
    for (rest, what) in [
        (video(1, 3, h, w, 2), "3 frames"),
        (video(1, 5, h, w, 2), "5 frames"),
        (video(2, 4, h, w, 2), "another batch"),
        (video(1, 4, h + s, w, 2), "another height"),
        (video(1, 4, h, w + s, 2), "another width"),
    ] {
        let e = err(vae.encode_resume(&state, &rest));
        assert!(e.contains(&format!("[1, 3, 4j, {h}, {w}] with j ≥ 1")), "{what}: {e}");
    }
    let e = err(vae.encode_resume(&state, &video(1, 0, h, w, 2)));
    assert!(e.contains("j ≥ 1"), "no frames: {e}");
    // a state of another model or dtype
    let (_, other) = model(&cfg22, DType::F32).encode_prefix(&video(1, 5, h22, w22, 3)).unwrap();
    let e = err(vae.encode_resume(&other, &video(1, 4, h22, w22, 2)));
    assert!(e.contains("another VAE"), "{e}");
    let (_, half) = model(&cfg21, DType::F16).encode_prefix(&video(1, 5, h, w, 3)).unwrap();
    let e = err(vae.encode_resume(&half, &video(1, 4, h, w, 2)));
    assert!(e.contains("another VAE") && e.contains("F16"), "{e}");
}
