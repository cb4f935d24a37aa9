//! A second small config of the architecture (6 blocks, 3 heads of 40 with the 16/12/12 RoPE
//! split, different h/w bases, MLP ratio 2, non-square 4×6×10 latent, text width 24), with
//! seeded random weights, against a scalar float64 evaluation of spec §3 written in this test.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::{MetaBackend, RandomBackend};
use wamachine_core::golden::compare;
use wamachine_core::{SplitDit, Stream};
use wamachine_cosmos::{Config, CosmosDit, DitInput};

const SEED: u64 = 7;
const B: usize = 2;
const M: usize = 5;

/// Every parameter of the model, as float64, exactly as the random backend serves it.
fn weights(cfg: &Config) -> HashMap<String, Vec<f64>> {
    let meta = MetaBackend::new();
    CosmosDit::new(cfg, meta.var_builder(DType::F32, &Device::Cpu)).unwrap();
    meta.requests()
        .into_iter()
        .map(|(key, req)| {
            let t = RandomBackend::new(SEED).tensor(&key, &req.shape.clone().into(), DType::F32, &Device::Cpu).unwrap();
            (key, t.flatten_all().unwrap().to_dtype(DType::F64).unwrap().to_vec1::<f64>().unwrap())
        })
        .collect()
}

fn lin(w: &[f64], x: &[f64]) -> Vec<f64> {
    w.chunks(x.len()).map(|row| row.iter().zip(x).map(|(a, b)| a * b).sum()).collect()
}

fn layer_norm(x: &[f64]) -> Vec<f64> {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    x.iter().map(|v| (v - mean) / (var + 1e-6).sqrt()).collect()
}

fn rms(x: &[f64], g: &[f64]) -> Vec<f64> {
    let r = (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64 + 1e-6).sqrt();
    x.iter().zip(g).map(|(v, g)| v / r * g).collect()
}

fn silu(x: &[f64]) -> Vec<f64> {
    x.iter().map(|v| v / (1.0 + (-v).exp())).collect()
}

fn gelu_erf(x: &[f64]) -> Vec<f64> {
    Tensor::new(x, &Device::Cpu).unwrap().gelu_erf().unwrap().to_vec1().unwrap()
}

fn modulate(x: &[f64], shift: &[f64], scale: &[f64]) -> Vec<f64> {
    layer_norm(x).iter().zip(shift).zip(scale).map(|((v, sh), sc)| v * (1.0 + sc) + sh).collect()
}

/// rotate-half RoPE on one head: channel j with j + d/2, angle φ_j
fn rope(x: &[f64], ang: &[f64]) -> Vec<f64> {
    let h = x.len() / 2;
    let mut y = x.to_vec();
    for j in 0..h {
        let (c, s) = (ang[j].cos(), ang[j].sin());
        y[j] = x[j] * c - x[j + h] * s;
        y[j + h] = x[j + h] * c + x[j] * s;
    }
    y
}

/// softmax(q kᵀ/√d) v for one head.
fn attend(q: &[Vec<f64>], k: &[Vec<f64>], v: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let scale = 1.0 / (q[0].len() as f64).sqrt();
    q.iter()
        .map(|qi| {
            let logits: Vec<f64> =
                k.iter().map(|kj| qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f64>() * scale).collect();
            let mx = logits.iter().cloned().fold(f64::MIN, f64::max);
            let e: Vec<f64> = logits.iter().map(|l| (l - mx).exp()).collect();
            let z: f64 = e.iter().sum();
            (0..v[0].len()).map(|c| e.iter().zip(v).map(|(a, vj)| a * vj[c]).sum::<f64>() / z).collect()
        })
        .collect()
}

struct Inputs {
    x: Vec<f64>,
    tau: Vec<Vec<f64>>,
    text: Vec<Vec<Vec<f64>>>,
    cmask: Vec<Vec<f64>>,
    pad: Vec<Vec<Vec<f64>>>,
}

/// spec §3 for one sample: returns (h_L per token, output [C, T, H, W]).
fn reference(cfg: &Config, w: &HashMap<String, Vec<f64>>, inp: &Inputs, b: usize) -> (Vec<Vec<f64>>, Vec<f64>) {
    let (c, t, hh, ww) = (cfg.in_channels, cfg.layout.latent_frames, cfg.layout.latent_height, cfg.layout.latent_width);
    let (d, heads, hd) = (cfg.model_channels, cfg.num_heads, cfg.head_dim());
    let (hp, wp) = (hh / 2, ww / 2);
    let g = |k: &str| &w[k];
    let xin = |ch: usize, tt: usize, y: usize, x: usize| -> f64 {
        if ch < c {
            inp.x[(((b * c + ch) * t + tt) * hh + y) * ww + x]
        } else if ch == c {
            inp.cmask[b][tt]
        } else {
            inp.pad[b][y][x]
        }
    };
    // §3.1 steps 1–3: patch features c·4 + m·2 + n, linear
    let mut tokens = Vec::new();
    let mut pos = Vec::new();
    for tt in 0..t {
        for yp in 0..hp {
            for xp in 0..wp {
                let f: Vec<f64> = (0..c + 2)
                    .flat_map(|ch| (0..2).flat_map(move |m| (0..2).map(move |n| (ch, m, n))))
                    .map(|(ch, m, n)| xin(ch, tt, 2 * yp + m, 2 * xp + n))
                    .collect();
                tokens.push(lin(g("x_embedder.proj.1.weight"), &f));
                pos.push((tt, yp, xp));
            }
        }
    }
    // §3.1 step 4: time embedding per frame
    let half = d / 2;
    let mut e_silu = Vec::new();
    let mut lora = Vec::new();
    for tt in 0..t {
        let tau = inp.tau[b][tt];
        let omega: Vec<f64> = (0..half).map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp()).collect();
        let s: Vec<f64> = omega.iter().map(|o| (tau * o).cos()).chain(omega.iter().map(|o| (tau * o).sin())).collect();
        lora.push(lin(g("t_embedder.1.linear_2.weight"), &silu(&lin(g("t_embedder.1.linear_1.weight"), &s))));
        e_silu.push(silu(&rms(&s, g("t_embedding_norm.weight"))));
    }
    // §3.1 step 5: RoPE angles [t (dim_t/2) | h (dim_h/2) | w (dim_w/2)]
    let r = cfg.rope_split();
    let freqs = |theta: f64, dim: usize| -> Vec<f64> {
        (0..dim / 2).map(|j| theta.powf(-((2 * j) as f64) / dim as f64)).collect()
    };
    let (ft, fh, fw) = (freqs(r.theta_t, r.dim_t), freqs(r.theta_h, r.dim_h), freqs(r.theta_w, r.dim_w));
    let angles: Vec<Vec<f64>> = pos
        .iter()
        .map(|&(tt, y, x)| {
            ft.iter()
                .map(|f| tt as f64 * f)
                .chain(fh.iter().map(|f| y as f64 * f))
                .chain(fw.iter().map(|f| x as f64 * f))
                .collect()
        })
        .collect();
    let frame = |n: usize| pos[n].0;
    let head = |v: &[f64], h: usize| v[h * hd..(h + 1) * hd].to_vec();
    let modulation = |key: &str, tt: usize, chunks: usize| -> Vec<Vec<f64>> {
        let m: Vec<f64> = lin(g(&format!("{key}.2.weight")), &lin(g(&format!("{key}.1.weight")), &e_silu[tt]))
            .iter()
            .zip(&lora[tt])
            .map(|(a, b)| a + b)
            .collect();
        (0..chunks).map(|i| m[i * d..(i + 1) * d].to_vec()).collect()
    };
    let text = &inp.text[b];
    for l in 0..cfg.num_blocks {
        let p = |k: &str| format!("blocks.{l}.{k}");
        // self-attention
        let ms: Vec<_> = (0..t).map(|tt| modulation(&p("adaln_modulation_self_attn"), tt, 3)).collect();
        let y: Vec<Vec<f64>> =
            tokens.iter().enumerate().map(|(n, h)| modulate(h, &ms[frame(n)][0], &ms[frame(n)][1])).collect();
        let mut concat = vec![vec![0.0; d]; tokens.len()];
        for h in 0..heads {
            let qk = |proj: &str, norm: &str| -> Vec<Vec<f64>> {
                y.iter()
                    .enumerate()
                    .map(|(n, yn)| rope(&rms(&head(&lin(g(&p(proj)), yn), h), g(&p(norm))), &angles[n]))
                    .collect()
            };
            let q = qk("self_attn.q_proj.weight", "self_attn.q_norm.weight");
            let k = qk("self_attn.k_proj.weight", "self_attn.k_norm.weight");
            let v: Vec<Vec<f64>> = y.iter().map(|yn| head(&lin(g(&p("self_attn.v_proj.weight")), yn), h)).collect();
            for (n, o) in attend(&q, &k, &v).into_iter().enumerate() {
                concat[n][h * hd..(h + 1) * hd].copy_from_slice(&o);
            }
        }
        for (n, hn) in tokens.iter_mut().enumerate() {
            let o = lin(g(&p("self_attn.output_proj.weight")), &concat[n]);
            hn.iter_mut().zip(o).zip(&ms[frame(n)][2]).for_each(|((a, o), gate)| *a += gate * o);
        }
        // cross-attention to the text, no RoPE, no mask
        let mc: Vec<_> = (0..t).map(|tt| modulation(&p("adaln_modulation_cross_attn"), tt, 3)).collect();
        let y: Vec<Vec<f64>> =
            tokens.iter().enumerate().map(|(n, h)| modulate(h, &mc[frame(n)][0], &mc[frame(n)][1])).collect();
        for h in 0..heads {
            let q: Vec<Vec<f64>> = y
                .iter()
                .map(|yn| rms(&head(&lin(g(&p("cross_attn.q_proj.weight")), yn), h), g(&p("cross_attn.q_norm.weight"))))
                .collect();
            let k: Vec<Vec<f64>> = text
                .iter()
                .map(|cm| rms(&head(&lin(g(&p("cross_attn.k_proj.weight")), cm), h), g(&p("cross_attn.k_norm.weight"))))
                .collect();
            let v: Vec<Vec<f64>> = text.iter().map(|cm| head(&lin(g(&p("cross_attn.v_proj.weight")), cm), h)).collect();
            for (n, o) in attend(&q, &k, &v).into_iter().enumerate() {
                concat[n][h * hd..(h + 1) * hd].copy_from_slice(&o);
            }
        }
        for (n, hn) in tokens.iter_mut().enumerate() {
            let o = lin(g(&p("cross_attn.output_proj.weight")), &concat[n]);
            hn.iter_mut().zip(o).zip(&mc[frame(n)][2]).for_each(|((a, o), gate)| *a += gate * o);
        }
        // MLP
        let mm: Vec<_> = (0..t).map(|tt| modulation(&p("adaln_modulation_mlp"), tt, 3)).collect();
        for (n, hn) in tokens.iter_mut().enumerate() {
            let y = modulate(hn, &mm[frame(n)][0], &mm[frame(n)][1]);
            let o = lin(g(&p("mlp.layer2.weight")), &gelu_erf(&lin(g(&p("mlp.layer1.weight")), &y)));
            hn.iter_mut().zip(o).zip(&mm[frame(n)][2]).for_each(|((a, o), gate)| *a += gate * o);
        }
    }
    // §3.3: final layer, unpatchify with (p1, p2, c), c fastest
    let co = cfg.out_channels;
    let mut out = vec![0.0; co * t * hh * ww];
    for (n, hn) in tokens.iter().enumerate() {
        let (tt, yp, xp) = pos[n];
        let m: Vec<f64> = lin(
            g("final_layer.adaln_modulation.2.weight"),
            &lin(g("final_layer.adaln_modulation.1.weight"), &e_silu[tt]),
        )
        .iter()
        .zip(&lora[tt][..2 * d])
        .map(|(a, b)| a + b)
        .collect();
        let o = lin(g("final_layer.linear.weight"), &modulate(hn, &m[..d], &m[d..]));
        for p1 in 0..2 {
            for p2 in 0..2 {
                for ch in 0..co {
                    out[((ch * t + tt) * hh + 2 * yp + p1) * ww + 2 * xp + p2] = o[(p1 * 2 + p2) * co + ch];
                }
            }
        }
    }
    (tokens, out)
}

#[test]
fn matches_a_float64_evaluation_of_the_spec() {
    let cfg = Config::from_golden_json(&common::other_golden_json()).unwrap();
    let dev = &Device::Cpu;
    let (c, t, hh, ww) = (cfg.in_channels, cfg.layout.latent_frames, cfg.layout.latent_height, cfg.layout.latent_width);
    let val = |i: usize, k: f64| ((i as f64 + 0.5) * k).sin() as f32 as f64;
    let x: Vec<f64> = (0..B * c * t * hh * ww).map(|i| 2.0 * val(i, 0.731)).collect();
    let tau = vec![vec![0.0, 0.0, 0.95, 0.95], vec![0.0, 0.3, 0.6, 0.9]];
    let cmask = vec![vec![1.0, 1.0, 0.0, 0.0]; B];
    let mut text: Vec<Vec<Vec<f64>>> = (0..B)
        .map(|b| {
            (0..M)
                .map(|m| (0..cfg.crossattn_emb_channels).map(|j| val((b * M + m) * 100 + j, 1.37)).collect())
                .collect()
        })
        .collect();
    text[0][M - 1] = vec![0.0; cfg.crossattn_emb_channels]; // zero padding row, attended to
                                                            // padding mask at 2× resolution: sample 0 zeros, sample 1 a pattern; nearest resize picks [2y][2x]
    let pad_full: Vec<Vec<Vec<f64>>> = (0..B)
        .map(|b| {
            (0..2 * hh)
                .map(|y| (0..2 * ww).map(|x| if b == 1 && (x * 7 + y * 3) % 5 < 2 { 1.0 } else { 0.0 }).collect())
                .collect()
        })
        .collect();
    let pad: Vec<Vec<Vec<f64>>> =
        pad_full.iter().map(|p| (0..hh).map(|y| (0..ww).map(|x| p[2 * y][2 * x]).collect()).collect()).collect();
    let inputs = Inputs { x, tau, text, cmask, pad };

    let dit = CosmosDit::new(&cfg, RandomBackend::new(SEED).var_builder(DType::F32, dev)).unwrap();
    let f32s = |v: Vec<f64>| v.into_iter().map(|a| a as f32).collect::<Vec<f32>>();
    let text_t =
        Tensor::from_vec(f32s(inputs.text.concat().concat()), (B, M, cfg.crossattn_emb_channels), dev).unwrap();
    let mask_t = cfg.layout.condition_mask(B, dev).unwrap();
    let pad_t = Tensor::from_vec(f32s(pad_full.concat().concat()), (B, 1, 2 * hh, 2 * ww), dev).unwrap();
    let cond = dit.prepare(&text_t, &mask_t, Some(&pad_t)).unwrap();
    let input = DitInput {
        x: Tensor::from_vec(f32s(inputs.x.clone()), (B, c, t, hh, ww), dev).unwrap(),
        timesteps: Tensor::from_vec(f32s(inputs.tau.concat()), (B, t), dev).unwrap(),
    };
    let (h0, ctx) = dit.embed(&input, &cond).unwrap();
    let h = dit.blocks(h0, 0..dit.num_layers(), &ctx, &cond).unwrap();
    assert_eq!(h.get(Stream::Joint).unwrap().dims(), &[B, t, hh / 2, ww / 2, cfg.model_channels]);
    let out = dit.output(h.clone(), &ctx, &cond).unwrap();
    assert_eq!(out.dims(), &[B, cfg.out_channels, t, hh, ww]);

    let w = weights(&cfg);
    let (mut h_ref, mut out_ref) = (Vec::new(), Vec::new());
    for b in 0..B {
        let (hb, ob) = reference(&cfg, &w, &inputs, b);
        h_ref.extend(hb.concat());
        out_ref.extend(ob);
    }
    let h_ref = Tensor::from_vec(h_ref, h.get(Stream::Joint).unwrap().dims(), dev).unwrap();
    let out_ref = Tensor::from_vec(out_ref, out.dims(), dev).unwrap();
    let (h_abs, h_rel) = compare(h.get(Stream::Joint).unwrap(), &h_ref).unwrap();
    let (o_abs, o_rel) = compare(&out, &out_ref).unwrap();
    println!("h_L rel {h_rel:.3e} (max abs {h_abs:.3e}); out rel {o_rel:.3e} (max abs {o_abs:.3e})");
    assert!(h_rel < 1e-5 && o_rel < 1e-5, "h_L {h_rel:e}, out {o_rel:e}");
}
