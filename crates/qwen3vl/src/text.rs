//! The language model (HF `Qwen3VLTextModel`, key tree `model.language_model.*`), forked from
//! candle-transformers' `qwen3_vl/text.rs` where it differs from HF (encoders.md §2):
//! interleaved M-RoPE from 3-D position ids instead of 1-D RoPE, a causal (and padding) mask for
//! the multi-token prefill, DeepStack injection after layers 0..k, and the final-norm hidden
//! states of every position instead of last-token logits. No KV cache: the encoder runs one
//! prefill per prompt.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Embedding, Linear, VarBuilder};
use candle_transformers::utils::repeat_kv;
use wamachine_core::nn::{attention, merge_heads, Activation, RmsNorm};

use crate::config::TextConfig;
use crate::position::{MRope, RopeIndex};
use crate::tap::{Probe, Tap};

/// cos/sin `[B, L, head_dim/2]` of the M-RoPE angles in the model dtype (HF casts them to the
/// activations' dtype), applied to channel pairs (k, k + d/2).
#[derive(Clone, Debug)]
pub struct TextRope {
    cos: Tensor,
    sin: Tensor,
}

impl TextRope {
    fn apply(&self, x: &Tensor) -> Result<Tensor> {
        candle_nn::rotary_emb::rope(&x.contiguous()?, &self.cos, &self.sin)
    }
}

/// GQA self-attention with per-head q/k RMSNorm before the rotary.
#[derive(Clone, Debug)]
pub struct TextAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    num_heads: usize,
    num_kv_heads: usize,
    head_dim: usize,
}

impl TextAttention {
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let (h, d, bias) = (cfg.hidden_size, cfg.head_dim, cfg.attention_bias);
        let (q, kv) = (cfg.num_attention_heads * d, cfg.num_key_value_heads * d);
        Ok(Self {
            q_proj: candle_nn::linear_b(h, q, bias, vb.pp("q_proj"))?,
            k_proj: candle_nn::linear_b(h, kv, bias, vb.pp("k_proj"))?,
            v_proj: candle_nn::linear_b(h, kv, bias, vb.pp("v_proj"))?,
            o_proj: candle_nn::linear_b(q, h, bias, vb.pp("o_proj"))?,
            q_norm: RmsNorm::new(d, cfg.rms_norm_eps, vb.pp("q_norm"))?,
            k_norm: RmsNorm::new(d, cfg.rms_norm_eps, vb.pp("k_norm"))?,
            num_heads: cfg.num_attention_heads,
            num_kv_heads: cfg.num_key_value_heads,
            head_dim: d,
        })
    }

    /// `[B, L, hidden]` → `[B, L, hidden]` with the additive `mask` `[B, 1, L, L]`.
    pub fn forward(&self, x: &Tensor, rope: &TextRope, mask: &Tensor) -> Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        let heads = |proj: &Linear, n: usize, norm: Option<&RmsNorm>| -> Result<Tensor> {
            let y = proj.forward(x)?.reshape((b, l, n, self.head_dim))?;
            let y = match norm {
                Some(norm) => norm.forward(&y)?,
                None => y,
            };
            y.transpose(1, 2)?.contiguous()
        };
        let q = rope.apply(&heads(&self.q_proj, self.num_heads, Some(&self.q_norm))?)?;
        let k = rope.apply(&heads(&self.k_proj, self.num_kv_heads, Some(&self.k_norm))?)?;
        let v = heads(&self.v_proj, self.num_kv_heads, None)?;
        let groups = self.num_heads / self.num_kv_heads;
        let (k, v) = (repeat_kv(k, groups)?, repeat_kv(v, groups)?);
        let out = attention(&q, &k, &v, Some(mask), 1.0 / (self.head_dim as f64).sqrt())?;
        self.o_proj.forward(&merge_heads(&out)?)
    }
}

/// SwiGLU: `down(act(gate x) · up x)`.
#[derive(Clone, Debug)]
pub struct TextMlp {
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    act: Activation,
}

impl TextMlp {
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Self {
            gate_proj: candle_nn::linear_no_bias(h, i, vb.pp("gate_proj"))?,
            up_proj: candle_nn::linear_no_bias(h, i, vb.pp("up_proj"))?,
            down_proj: candle_nn::linear_no_bias(i, h, vb.pp("down_proj"))?,
            act: cfg.hidden_act,
        })
    }
}

impl Module for TextMlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let gate = self.act.forward(&self.gate_proj.forward(x)?)?;
        self.down_proj.forward(&(gate * self.up_proj.forward(x)?)?)
    }
}

/// Pre-norm decoder layer: `x + attn(RMS x)`, then `x + MLP(RMS x)`.
#[derive(Clone, Debug)]
pub struct DecoderLayer {
    input_layernorm: RmsNorm,
    self_attn: TextAttention,
    post_attention_layernorm: RmsNorm,
    mlp: TextMlp,
}

impl DecoderLayer {
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let (h, eps) = (cfg.hidden_size, cfg.rms_norm_eps);
        Ok(Self {
            input_layernorm: RmsNorm::new(h, eps, vb.pp("input_layernorm"))?,
            self_attn: TextAttention::new(cfg, vb.pp("self_attn"))?,
            post_attention_layernorm: RmsNorm::new(h, eps, vb.pp("post_attention_layernorm"))?,
            mlp: TextMlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    pub fn forward(&self, x: &Tensor, rope: &TextRope, mask: &Tensor) -> Result<Tensor> {
        let x = (x + self.self_attn.forward(&self.input_layernorm.forward(x)?, rope, mask)?)?;
        &x + self.mlp.forward(&self.post_attention_layernorm.forward(&x)?)?
    }
}

/// The image-token rows of a batch, `[B·L]`-flattened in prompt order (HF `visual_pos_masks`),
/// and the DeepStack features to add there after text layers 0, 1, ….
#[derive(Clone, Debug)]
pub struct DeepStack<'a> {
    /// Flat row indices `b·L + l` (u32), one per image token.
    pub rows: &'a Tensor,
    /// `[n_tokens, hidden]` per text layer.
    pub features: &'a [Tensor],
}

/// HF `Qwen3VLTextModel`.
#[derive(Clone, Debug)]
pub struct TextModel {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    rope: MRope,
}

impl TextModel {
    pub fn new(cfg: &TextConfig, vb: VarBuilder) -> Result<Self> {
        let embed = vb.pp("embed_tokens").get((cfg.vocab_size, cfg.hidden_size), "weight")?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::new(cfg, vb.pp(format!("layers.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            embed_tokens: Embedding::new(embed, cfg.hidden_size),
            layers,
            norm: RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, vb.pp("norm"))?,
            rope: MRope::new(cfg),
        })
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    pub fn dtype(&self) -> DType {
        self.embed_tokens.embeddings().dtype()
    }

    pub fn device(&self) -> &Device {
        self.embed_tokens.embeddings().device()
    }

    pub fn mrope(&self) -> &MRope {
        &self.rope
    }

    /// Token embeddings `[B, L, hidden]` of `input_ids` `[B, L]` (u32).
    pub fn embed(&self, input_ids: &Tensor) -> Result<Tensor> {
        self.embed_tokens.forward(input_ids)
    }

    /// The decoder on `inputs_embeds` `[B, L, hidden]` (HF `language_model(inputs_embeds=…,
    /// position_ids=…, attention_mask=…, visual_pos_masks=…, deepstack_visual_embeds=…)`):
    /// the final-norm hidden states `[B, L, hidden]` of every position.
    pub fn forward(
        &self,
        inputs_embeds: &Tensor,
        index: &RopeIndex,
        attention_mask: Option<&[Vec<bool>]>,
        deepstack: Option<DeepStack>,
        tap: &mut impl Tap,
    ) -> Result<Tensor> {
        let (b, l, hidden) = inputs_embeds.dims3()?;
        if (index.batch(), index.len()) != (b, l) {
            candle_core::bail!(
                "position ids are [3, {}, {}] for inputs_embeds {:?}",
                index.batch(),
                index.len(),
                inputs_embeds.dims()
            );
        }
        let device = inputs_embeds.device();
        let (cos, sin) = self.rope.cos_sin(index, device)?;
        tap.record(Probe::RopeCos, &cos)?;
        tap.record(Probe::RopeSin, &sin)?;
        let rope = TextRope { cos: cos.to_dtype(self.dtype())?, sin: sin.to_dtype(self.dtype())? };
        let mask = causal_mask(b, l, attention_mask, device)?;
        let mut h = inputs_embeds.to_dtype(self.dtype())?;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h, &rope, &mask)?;
            tap.record(Probe::TextLayer(i), &h)?;
            if let Some(ds) = deepstack.as_ref().and_then(|d| d.features.get(i).map(|f| (d.rows, f))) {
                // hidden[visual] += feature (rows in prompt order)
                h = h
                    .reshape((b * l, hidden))?
                    .index_add(ds.0, &ds.1.to_dtype(h.dtype())?, 0)?
                    .reshape((b, l, hidden))?;
                tap.record(Probe::AfterDeepstack(i), &h)?;
            }
        }
        self.norm.forward(&h)
    }
}

/// Additive mask `[B, 1, L, L]` (f32): 0 where key j ≤ query i and j is not padding, else the
/// f32 minimum (HF's eager mask value, so a fully padded query row stays finite).
pub fn causal_mask(b: usize, l: usize, attention_mask: Option<&[Vec<bool>]>, device: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(b * l * l);
    for bi in 0..b {
        for i in 0..l {
            data.extend((0..l).map(|j| if j <= i && attention_mask.is_none_or(|m| m[bi][j]) { 0.0 } else { f32::MIN }));
        }
    }
    Tensor::from_vec(data, (b, 1, l, l), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use candle_nn::VarMap;

    fn set(map: &VarMap, key: &str, t: Tensor) {
        map.data().lock().unwrap().get(key).unwrap().set(&t).unwrap();
    }

    #[test]
    fn mask_is_causal_and_masks_padding() {
        let m = causal_mask(1, 3, Some(&[vec![false, true, true]]), &Device::Cpu).unwrap();
        let m = m.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let x = f32::MIN;
        assert_eq!(m, vec![x, x, x, x, 0.0, x, x, 0.0, 0.0]);
    }

    /// One layer with hand-set weights against a direct f64 evaluation of HF's equations.
    #[test]
    fn decoder_layer_matches_hand_computation() {
        let mut cfg = Config::qwen3_vl_2b().text;
        (cfg.hidden_size, cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim) = (4, 2, 1, 2);
        (cfg.intermediate_size, cfg.mrope_section) = (3, [1, 0, 0]);
        let map = VarMap::new();
        let layer = DecoderLayer::new(&cfg, VarBuilder::from_varmap(&map, DType::F64, &Device::Cpu)).unwrap();
        let dev = &Device::Cpu;
        let mat = |r: usize, c: usize, s: f64| {
            Tensor::from_vec((0..r * c).map(|i| ((i as f64 + 1.0) * s).sin()).collect::<Vec<_>>(), (r, c), dev).unwrap()
        };
        let (wq, wk, wv, wo) = (mat(4, 4, 0.3), mat(2, 4, 0.7), mat(2, 4, 1.1), mat(4, 4, 0.5));
        let (wg, wu, wd) = (mat(3, 4, 0.9), mat(3, 4, 1.3), mat(4, 3, 0.4));
        for (k, t) in [
            ("self_attn.q_proj.weight", &wq),
            ("self_attn.k_proj.weight", &wk),
            ("self_attn.v_proj.weight", &wv),
            ("self_attn.o_proj.weight", &wo),
            ("mlp.gate_proj.weight", &wg),
            ("mlp.up_proj.weight", &wu),
            ("mlp.down_proj.weight", &wd),
        ] {
            set(&map, k, t.clone());
        }
        let g = |v: [f64; 4]| Tensor::new(&v, dev).unwrap();
        set(&map, "input_layernorm.weight", g([1.0, 0.5, 1.5, 1.0]));
        set(&map, "post_attention_layernorm.weight", g([0.8, 1.2, 1.0, 0.9]));
        set(&map, "self_attn.q_norm.weight", Tensor::new(&[1.0f64, 2.0], dev).unwrap());
        set(&map, "self_attn.k_norm.weight", Tensor::new(&[0.5f64, 1.0], dev).unwrap());
        let x: Vec<Vec<f64>> = (0..3).map(|t| (0..4).map(|c| ((t * 4 + c) as f64 * 0.37).cos()).collect()).collect();
        let xt = Tensor::new(x.clone(), dev).unwrap().unsqueeze(0).unwrap();
        // positions 0, 1, 2 (text only): ω_0 = 1 on the single frequency
        let rope = MRope::new(&cfg);
        let idx = RopeIndex::new(&Config { text: cfg.clone(), ..Config::qwen3_vl_2b() }, &[vec![1, 2, 3]], None, &[])
            .unwrap();
        let (cos, sin) = rope.cos_sin(&idx, dev).unwrap();
        let tr = TextRope { cos: cos.to_dtype(DType::F64).unwrap(), sin: sin.to_dtype(DType::F64).unwrap() };
        let y = layer.forward(&xt, &tr, &causal_mask(1, 3, None, dev).unwrap()).unwrap();
        let y = y.squeeze(0).unwrap().to_vec2::<f64>().unwrap();

        let m2 = |t: &Tensor| t.to_vec2::<f64>().unwrap();
        let (wq, wk, wv, wo, wg, wu, wd) = (m2(&wq), m2(&wk), m2(&wv), m2(&wo), m2(&wg), m2(&wu), m2(&wd));
        let lin = |w: &Vec<Vec<f64>>, v: &[f64]| {
            w.iter().map(|r| r.iter().zip(v).map(|(a, b)| a * b).sum()).collect::<Vec<f64>>()
        };
        let rms = |v: &[f64], g: &[f64]| {
            let s = (v.iter().map(|a| a * a).sum::<f64>() / v.len() as f64 + 1e-6).sqrt();
            v.iter().zip(g).map(|(a, g)| a / s * g).collect::<Vec<f64>>()
        };
        let rot = |v: &[f64], p: f64| vec![v[0] * p.cos() - v[1] * p.sin(), v[1] * p.cos() + v[0] * p.sin()];
        let silu = |a: f64| a / (1.0 + (-a).exp());
        let n1: Vec<Vec<f64>> = x.iter().map(|v| rms(v, &[1.0, 0.5, 1.5, 1.0])).collect();
        for i in 0..3 {
            let q = lin(&wq, &n1[i]);
            let mut attn = Vec::new();
            for h in 0..2 {
                let qh = rot(&rms(&q[2 * h..2 * h + 2], &[1.0, 2.0]), i as f64);
                let logits: Vec<f64> = (0..=i)
                    .map(|j| {
                        let kj = rot(&rms(&lin(&wk, &n1[j]), &[0.5, 1.0]), j as f64);
                        (qh[0] * kj[0] + qh[1] * kj[1]) / 2f64.sqrt()
                    })
                    .collect();
                let z: f64 = logits.iter().map(|a| a.exp()).sum();
                for c in 0..2 {
                    attn.push((0..=i).map(|j| logits[j].exp() / z * lin(&wv, &n1[j])[c]).sum::<f64>());
                }
            }
            let h1: Vec<f64> = x[i].iter().zip(lin(&wo, &attn)).map(|(a, b)| a + b).collect();
            let n2 = rms(&h1, &[0.8, 1.2, 1.0, 0.9]);
            let act: Vec<f64> = lin(&wg, &n2).iter().zip(lin(&wu, &n2)).map(|(g, u)| silu(*g) * u).collect();
            let want: Vec<f64> = h1.iter().zip(lin(&wd, &act)).map(|(a, b)| a + b).collect();
            for c in 0..4 {
                // RMSNorm statistics run in f32
                assert!((y[i][c] - want[c]).abs() < 1e-5, "token {i} ch {c}: {} vs {}", y[i][c], want[c]);
            }
        }
    }
}
