//! A second, random small configuration: shapes and invariants (causality, left padding,
//! per-image vision attention, DeepStack rows, text-only prompts, bf16 path).

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::RandomBackend;
use wamachine_core::golden::compare;
use wamachine_qwen3vl::{Config, Grid, Inputs, Probe, Qwen3VL, Tap};

const IMG: u32 = 60;
const VS: u32 = 58;
const VE: u32 = 59;

fn config() -> Config {
    let mut cfg = Config::qwen3_vl_2b();
    let t = &mut cfg.text;
    (t.hidden_size, t.num_hidden_layers, t.num_attention_heads, t.num_key_value_heads, t.head_dim) = (32, 2, 4, 2, 8);
    (t.intermediate_size, t.vocab_size, t.mrope_section) = (48, 64, [2, 1, 1]);
    let v = &mut cfg.vision;
    (v.depth, v.hidden_size, v.num_heads, v.intermediate_size) = (3, 16, 2, 32);
    (v.patch_size, v.out_hidden_size, v.num_position_embeddings) = (2, 32, 16);
    v.deepstack_visual_indexes = vec![2, 0]; // out of order on purpose: features follow block order
    (cfg.image_token_id, cfg.video_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id) = (IMG, 61, VS, VE);
    cfg.validate().unwrap();
    cfg
}

fn model(dtype: DType) -> Qwen3VL {
    Qwen3VL::new(&config(), RandomBackend::new(7).var_builder(dtype, &Device::Cpu)).unwrap()
}

fn pixels(grid: Grid, seed: f32) -> Tensor {
    let n = grid.patches() * 24;
    Tensor::from_vec(
        (0..n).map(|i| (i as f32 * 0.37 + seed).sin()).collect::<Vec<_>>(),
        (grid.patches(), 24),
        &Device::Cpu,
    )
    .unwrap()
}

/// text, vision_start, image tokens, vision_end, text.
fn prompt(before: &[u32], grid: Grid, after: &[u32]) -> Vec<u32> {
    let mut ids = before.to_vec();
    ids.push(VS);
    ids.extend(std::iter::repeat_n(IMG, grid.tokens(2)));
    ids.push(VE);
    ids.extend_from_slice(after);
    ids
}

fn inputs(rows: &[Vec<u32>], mask: Option<Vec<Vec<u32>>>, images: &[(Grid, f32)]) -> Inputs {
    let (b, l) = (rows.len(), rows[0].len());
    let ids = Tensor::from_vec(rows.concat(), (b, l), &Device::Cpu).unwrap();
    let mask = mask.map(|m| Tensor::from_vec(m.concat(), (b, l), &Device::Cpu).unwrap());
    let pv = (!images.is_empty())
        .then(|| Tensor::cat(&images.iter().map(|&(g, s)| pixels(g, s)).collect::<Vec<_>>(), 0).unwrap());
    Inputs {
        input_ids: ids,
        attention_mask: mask,
        pixel_values: pv,
        image_grid_thw: images.iter().map(|&(g, _)| g).collect(),
    }
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    compare(a, b).unwrap().0
}

#[test]
fn causal_prefill_and_shapes() {
    let m = model(DType::F32);
    let g = Grid::new(1, 4, 6);
    let a = prompt(&[1, 2, 3], g, &[4, 5]);
    let mut b = a.clone();
    *b.last_mut().unwrap() = 9;
    let ha = m.forward(&inputs(std::slice::from_ref(&a), None, &[(g, 0.0)])).unwrap();
    let hb = m.forward(&inputs(&[b], None, &[(g, 0.0)])).unwrap();
    let l = a.len();
    assert_eq!(ha.dims(), &[1, l, 32]);
    // a later token never changes an earlier position; the last one does change
    assert!(max_abs(&ha.narrow(1, 0, l - 1).unwrap(), &hb.narrow(1, 0, l - 1).unwrap()) < 1e-6);
    assert!(max_abs(&ha.narrow(1, l - 1, 1).unwrap(), &hb.narrow(1, l - 1, 1).unwrap()) > 1e-3);
    // the image changes the image positions and everything after, not the text before
    let hc = m.forward(&inputs(&[a], None, &[(g, 1.0)])).unwrap();
    assert!(max_abs(&ha.narrow(1, 0, 4).unwrap(), &hc.narrow(1, 0, 4).unwrap()) < 1e-6);
    assert!(max_abs(&ha.narrow(1, 4, 1).unwrap(), &hc.narrow(1, 4, 1).unwrap()) > 1e-3);
}

#[test]
fn left_padded_batch_equals_single_prompts() {
    let m = model(DType::F32);
    let (ga, gb) = (Grid::new(1, 2, 4), Grid::new(1, 4, 4));
    let a = prompt(&[7, 8], ga, &[9]);
    let b = prompt(&[1, 2, 3, 4], gb, &[5, 6]);
    let pad = b.len() - a.len();
    let padded: Vec<u32> = std::iter::repeat_n(0, pad).chain(a.iter().copied()).collect();
    let mask = vec![
        std::iter::repeat_n(0, pad).chain(std::iter::repeat_n(1, a.len())).collect::<Vec<u32>>(),
        vec![1; b.len()],
    ];
    let both = m.forward(&inputs(&[padded, b.clone()], Some(mask), &[(ga, 0.3), (gb, 0.6)])).unwrap();
    let ha = m.forward(&inputs(std::slice::from_ref(&a), None, &[(ga, 0.3)])).unwrap();
    let hb = m.forward(&inputs(&[b], None, &[(gb, 0.6)])).unwrap();
    let (_, rel_a) = compare(&both.get(0).unwrap().narrow(0, pad, a.len()).unwrap(), &ha.get(0).unwrap()).unwrap();
    let (_, rel_b) = compare(&both.get(1).unwrap(), &hb.get(0).unwrap()).unwrap();
    assert!(rel_a < 1e-5 && rel_b < 1e-5, "{rel_a} {rel_b}");
    // padded rows stay finite (HF's finite mask value)
    assert!(both.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite()));
}

#[test]
fn vision_attends_within_each_image() {
    let m = model(DType::F32);
    let (ga, gb) = (Grid::new(1, 2, 4), Grid::new(1, 4, 2));
    let pa = pixels(ga, 0.1);
    let pb = pixels(gb, 0.2);
    let both = m.visual().forward(&Tensor::cat(&[&pa, &pb], 0).unwrap(), &[ga, gb]).unwrap();
    let alone = m.visual().forward(&pb, &[gb]).unwrap();
    let (_, rel) = compare(&both.image_embeds.narrow(0, 2, 2).unwrap(), &alone.image_embeds).unwrap();
    assert!(rel < 1e-6, "{rel}");
    assert_eq!(both.deepstack.len(), 2);
    assert_eq!(both.deepstack[0].dims(), &[4, 32]);
}

/// Collects the DeepStack features and the text layer outputs around the first injection.
#[derive(Default)]
struct Rows {
    deepstack: Vec<Tensor>,
    layer0: Option<Tensor>,
    after0: Option<Tensor>,
}

impl Tap for Rows {
    fn record(&mut self, probe: Probe, t: &Tensor) -> candle_core::Result<()> {
        match probe {
            Probe::Deepstack(_) => self.deepstack.push(t.clone()),
            Probe::TextLayer(0) => self.layer0 = Some(t.clone()),
            Probe::AfterDeepstack(0) => self.after0 = Some(t.clone()),
            _ => {}
        }
        Ok(())
    }
}

#[test]
fn deepstack_is_added_at_image_rows_in_block_order() {
    let m = model(DType::F32);
    let g = Grid::new(1, 4, 2);
    let ids = prompt(&[1], g, &[2]);
    let mut rows = Rows::default();
    m.forward_tapped(&inputs(&[ids], None, &[(g, 0.5)]), &mut rows).unwrap();
    let diff = (rows.after0.unwrap() - rows.layer0.unwrap()).unwrap().squeeze(0).unwrap();
    // tokens: 1, vs, img, img, ve, 2 → rows 2, 3 get the block-0 feature (merger 1, listed first)
    let zeros = Tensor::zeros((2, 32), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(max_abs(&diff.narrow(0, 0, 2).unwrap(), &zeros), 0.0);
    assert_eq!(max_abs(&diff.narrow(0, 4, 2).unwrap(), &zeros), 0.0);
    assert!(max_abs(&diff.narrow(0, 2, 2).unwrap(), &rows.deepstack[0]) < 1e-6);
}

#[test]
fn text_only_prompts_use_one_position_per_token() {
    let m = model(DType::F32);
    let inp = inputs(&[vec![3, 4, 5, 6]], None, &[]);
    let idx = m.rope_index(&inp).unwrap();
    for axis in 0..3 {
        assert_eq!((0..4).map(|l| idx.get(axis, 0, l)).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
    }
    assert_eq!(m.forward(&inp).unwrap().dims(), &[1, 4, 32]);
}

#[test]
fn bf16_speed_path_tracks_f32() {
    let g = Grid::new(1, 4, 6);
    let inp = inputs(&[prompt(&[1, 2, 3], g, &[4, 5])], None, &[(g, 0.0)]);
    let f32 = model(DType::F32).forward(&inp).unwrap();
    let bf16 = model(DType::BF16).forward(&inp).unwrap();
    assert_eq!(bf16.dtype(), DType::BF16);
    let (_, rel) = compare(&bf16, &f32).unwrap();
    println!("qwen3vl bf16 vs f32 last hidden state: rel_l2 {rel:.3e}");
    assert!(rel < 2e-2, "bf16 vs f32: {rel}");
}

#[test]
fn bad_inputs_are_named() {
    let m = model(DType::F32);
    let g = Grid::new(1, 4, 6);
    // one image token too few
    let mut ids = prompt(&[1], g, &[2]);
    ids.remove(3);
    let err = m.forward(&inputs(&[ids], None, &[(g, 0.0)])).unwrap_err().to_string();
    assert!(err.contains("needs 6 image tokens"), "{err}");
    // pixel rows that do not match the grid
    let mut inp = inputs(&[prompt(&[1], g, &[2])], None, &[(g, 0.0)]);
    inp.image_grid_thw = vec![Grid::new(1, 4, 4)];
    let err = m.forward(&inp).unwrap_err().to_string();
    assert!(err.contains("needs 4 image tokens") || err.contains("pixel_values"), "{err}");
}
