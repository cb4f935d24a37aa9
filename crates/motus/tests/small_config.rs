//! A second configuration of the architecture (other depth, heads, head dim, widths, patch,
//! action/state dims, chunk length, registers, context length), random weights: shapes, segment
//! equality, batch consistency and the sampler glue — nothing assumes the shipped sizes.

mod common;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use common::{assert_bitwise, rel_l2, GOLDEN};
use serde_json::Value;
use wamachine_core::checkpoint::RandomBackend;
use wamachine_core::{SplitDit, Stream};
use wamachine_motus::{Condition, Config, Motus, MotusInput, MotusSolver, VlmFeatures};
use wamachine_solver::{FlowConfig, SeededNoise};

fn small_config() -> Config {
    let text = std::fs::read_to_string(format!("{GOLDEN}/config.json")).unwrap();
    let mut j: Value = serde_json::from_str(&text).unwrap();
    let set = |j: &mut Value, path: &[&str], v: Value| {
        let (last, parents) = path.split_last().unwrap();
        let mut node = j;
        for p in parents {
            node = &mut node[*p];
        }
        node[*last] = v;
    };
    for (k, v) in [
        ("dim", 48),
        ("ffn_dim", 80),
        ("num_heads", 2),
        ("num_layers", 6),
        ("in_dim", 4),
        ("out_dim", 4),
        ("text_dim", 24),
        ("text_len", 12),
        ("freq_dim", 64),
    ] {
        set(&mut j, &["wan_config_json", k], v.into());
    }
    set(&mut j, &["wan_defaults_not_in_config_json", "patch_size"], serde_json::json!([1, 1, 2]));
    for (k, v) in [
        ("dim", 24),
        ("ffn_dim", 40),
        ("num_layers", 6),
        ("state_dim", 5),
        ("action_dim", 7),
        ("chunk_size", 9),
        ("num_registers", 2),
        ("video_feature_dim", 48),
    ] {
        set(&mut j, &["ActionExpertConfig", k], v.into());
    }
    for (k, v) in [("dim", 20), ("ffn_dim", 36), ("num_layers", 6), ("vlm_input_dim", 40)] {
        set(&mut j, &["UndExpertConfig", k], v.into());
    }
    set(&mut j, &["qwen3vl_config_json", "text_config", "hidden_size"], 40.into());
    set(&mut j, &["qwen3vl_config_json", "vision_config", "out_hidden_size"], 40.into());
    Config::from_golden_json(&j).unwrap()
}

/// Raw per-replan and per-step inputs of a batch.
struct Raw {
    vlm: Tensor,
    t5: Tensor,
    c0: Tensor,
    state: Tensor,
    future: Tensor,
    action: Tensor,
}

impl Raw {
    fn draw(batch: usize, seed: u64) -> Self {
        let mut noise = SeededNoise::new(seed);
        let mut draw = |shape: &[usize]| noise.standard_normal(shape, &Device::Cpu).unwrap();
        Self {
            vlm: draw(&[batch, 9, 40]),
            t5: draw(&[batch, 7, 24]),
            c0: draw(&[batch, 4, 1, 4, 6]),
            state: draw(&[batch, 5]),
            future: draw(&[batch, 4, 2, 4, 6]),
            action: draw(&[batch, 8, 7]),
        }
    }

    /// Sample `b` of the batch.
    fn sample(&self, b: usize) -> Self {
        let pick = |t: &Tensor| t.narrow(0, b, 1).unwrap();
        Self {
            vlm: pick(&self.vlm),
            t5: pick(&self.t5),
            c0: pick(&self.c0),
            state: pick(&self.state),
            future: pick(&self.future),
            action: pick(&self.action),
        }
    }

    fn build(&self, model: &Motus) -> (Condition, MotusInput) {
        let vlm = VlmFeatures::new(self.vlm.clone()).unwrap();
        let text = Arc::new(model.text_context(&self.t5).unwrap());
        let cond = model.condition(&vlm, text, &self.state, &self.c0, 3).unwrap();
        let video = Tensor::cat(&[&self.c0, &self.future], 2).unwrap();
        (cond, MotusInput { video, action: self.action.clone(), t_video: 600.0, t_action: 400.0 })
    }
}

fn small_model() -> Motus {
    let cfg = small_config();
    assert_eq!((cfg.num_layers(), cfg.head_dim(), cfg.action.num_tokens()), (6, 24, 11));
    Motus::new(&cfg, RandomBackend::new(7).var_builder(DType::F32, &Device::Cpu)).unwrap()
}

#[test]
fn shapes_and_segments() {
    let model = small_model();
    let (cond, input) = Raw::draw(1, 1).build(&model);
    assert_eq!(cond.grid(), (3, 4, 3));
    let (h0, ctx) = model.embed(&input, &cond).unwrap();
    let dims = |h: &wamachine_core::Hidden, s| h.get(s).unwrap().dims().to_vec();
    assert_eq!(
        (dims(&h0, Stream::Video), dims(&h0, Stream::Action), dims(&h0, Stream::Und)),
        (vec![1, 36, 48], vec![1, 11, 24], vec![1, 9, 20])
    );
    let whole = model.blocks(h0.clone(), 0..6, &ctx, &cond).unwrap();
    let mut h = h0.clone();
    for range in [0..1, 1..3, 3..5, 5..6] {
        let before = h.clone();
        h = model.blocks(h, range, &ctx, &cond).unwrap();
        // every stream, und included, is carried and changed by every segment
        for s in [Stream::Video, Stream::Action, Stream::Und] {
            assert!(rel_l2(h.get(s).unwrap(), before.get(s).unwrap()) > 1e-3, "{s} unchanged");
        }
    }
    for s in [Stream::Video, Stream::Action, Stream::Und] {
        assert_bitwise(h.get(s).unwrap(), whole.get(s).unwrap(), &format!("{s} after segments"));
    }
    let out = model.output(whole, &ctx, &cond).unwrap();
    assert_eq!(out.video.dims(), &[1, 4, 3, 4, 6]);
    assert_eq!(out.action_tokens.dims(), &[1, 11, 7]);
    assert_eq!(out.action.dims(), &[1, 8, 7]);
    assert_bitwise(&out.action, &out.action_tokens.narrow(1, 1, 8).unwrap(), "action rows 1..=N");
    let sum = out.video.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(sum.is_finite() && sum > 0.0);
}

#[test]
fn a_batch_equals_its_samples() {
    let model = small_model();
    let raw = Raw::draw(2, 3);
    let (cond, input) = raw.build(&model);
    let out = model.forward(&input, &cond).unwrap();
    for b in 0..2 {
        let (cond_b, input_b) = raw.sample(b).build(&model);
        let o = model.forward(&input_b, &cond_b).unwrap();
        assert!(rel_l2(&o.video, &out.video.narrow(0, b, 1).unwrap()) < 1e-6, "video sample {b}");
        assert!(rel_l2(&o.action_tokens, &out.action_tokens.narrow(0, b, 1).unwrap()) < 1e-6, "action sample {b}");
    }
}

#[test]
fn per_sample_timesteps_give_each_sample_its_own_forward() {
    // training: one batch, each sample at its own (t_video, t_action)
    let model = small_model();
    let raw = Raw::draw(2, 4);
    let (cond, input) = raw.build(&model);
    let (t_video, t_action) = ([900.0, 250.0], [100.0, 700.0]);
    let (h, _) = model.embed(&input, &cond).unwrap();
    let per_sample = |t: &[f64]| Tensor::new(t, &Device::Cpu).unwrap();
    let ctx = model.step_per_sample(&per_sample(&t_video), &per_sample(&t_action)).unwrap();
    let out = model.output(model.blocks(h, 0..6, &ctx, &cond).unwrap(), &ctx, &cond).unwrap();
    for b in 0..2 {
        let (cond_b, input_b) = raw.sample(b).build(&model);
        let o = model.forward(&MotusInput { t_video: t_video[b], t_action: t_action[b], ..input_b }, &cond_b).unwrap();
        assert!(rel_l2(&o.video, &out.video.narrow(0, b, 1).unwrap()) < 1e-6, "video sample {b}");
        assert!(rel_l2(&o.action_tokens, &out.action_tokens.narrow(0, b, 1).unwrap()) < 1e-6, "action sample {b}");
    }
    let err = model.step_per_sample(&per_sample(&t_video), &per_sample(&[1.0])).unwrap_err().to_string();
    assert!(err.contains("video timesteps [2] for action timesteps [1]"), "{err}");
}

#[test]
fn sampler_runs_ten_steps_with_the_frame0_reset() {
    let model = small_model();
    let raw = Raw::draw(1, 5);
    let (cond, input) = raw.build(&model);
    let solver = MotusSolver::new(FlowConfig::motus(), &cond).unwrap();
    let start = solver.start(&input.video, &input.action, 0).unwrap();
    let mut times = Vec::new();
    let end = solver.run(&model, &cond, start, |s, _| times.push(solver.input(s).unwrap().t_video)).unwrap();
    assert_eq!(times.len(), 10);
    assert_eq!(times[3], 700.0);
    let (video, actions) = solver.sample(&end).unwrap();
    assert_eq!(actions.dims(), &[1, 8, 7]);
    assert_bitwise(&video.narrow(2, 0, 1).unwrap(), &raw.c0, "frame 0 after the solve");
    // a mismatched latent is rejected with the expected shape
    let bad = MotusInput { video: raw.future.clone(), ..input };
    let err = model.forward(&bad, &cond).unwrap_err().to_string();
    assert!(err.contains("[1, 4, 3, 4, 6]"), "{err}");
}
