//! ψ of each adapter: the predicted next observation comes from the VAE-decoded predicted
//! frames, in the model-input space of the real observation (same fields, shapes, ranges), and
//! takes the frames and states the specs name.

mod common;

use candle_core::{DType, Device, Tensor};
use wamachine_policy::build::{self, BuildOptions, Size};
use wamachine_policy::Adapter;
use wamachine_stateful::{BranchSample, Observation, WamModel};

fn noise(shape: &[usize], seed: u64) -> Tensor {
    wamachine_solver::SeededNoise::new(seed).standard_normal(shape, &Device::Cpu).unwrap()
}

fn same_layout(predicted: &Observation, real: &Observation) {
    for (name, r) in real.fields() {
        let p = predicted.get(name).unwrap();
        assert_eq!(p.dims(), r.dims(), "field `{name}`");
    }
    assert_eq!(predicted.index, real.index + 1);
}

fn range(t: &Tensor) -> (f32, f32) {
    let v = t.flatten_all().unwrap().to_dtype(DType::F32).unwrap().to_vec1::<f32>().unwrap();
    v.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), x| (lo.min(*x), hi.max(*x)))
}

fn small() -> BuildOptions {
    BuildOptions::cpu(Size::Small, 5)
}

#[test]
fn cosmos_predicts_the_generated_frames_and_future_proprio() {
    let cfg = build::cosmos_config(Size::Small);
    let built = build::cosmos(&small()).unwrap();
    let text = noise(&[1, 16, cfg.crossattn_emb_channels], 9);
    let adapter = built.policy.adapter().with_instruction("pick up the black bowl", &text).unwrap();
    let obs = adapter.preprocess(&common::cosmos_obs(0), 4).unwrap();
    let cond = adapter.condition(&obs).unwrap();
    let sample = noise(&[1, 16, 9, 4, 4], 1);
    let p = adapter.forecast(&[BranchSample { tracks: vec![sample.clone()] }], &cond, &obs).unwrap().unwrap();
    same_layout(&p, &obs);
    for camera in ["primary", "wrist"] {
        let (lo, hi) = range(p.get(camera).unwrap());
        assert!(lo >= -1.0 && hi <= 1.0 && hi > lo, "{camera}: [{lo}, {hi}]");
    }
    let want = cfg.layout.read_future_proprio(&sample).unwrap().unwrap().squeeze(0).unwrap();
    assert_eq!(p.get("state").unwrap().to_vec1::<f32>().unwrap(), want.to_vec1::<f32>().unwrap());
    // the decoded future images depend on the generated frames 6 / 7 of the sample
    let mut other = sample.narrow(2, 0, 6).unwrap();
    other = Tensor::cat(&[&other, &noise(&[1, 16, 3, 4, 4], 2)], 2).unwrap();
    let q = adapter.forecast(&[BranchSample { tracks: vec![other] }], &cond, &obs).unwrap().unwrap();
    let diff = (q.get("primary").unwrap() - p.get("primary").unwrap()).unwrap().abs().unwrap();
    assert!(diff.max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    // the prediction is itself an observation the adapter conditions on
    adapter.condition(&p).unwrap();
}

#[test]
fn fastwam_predicts_the_nearest_decoded_frame_split_into_cameras() {
    let cfg = build::fastwam_config(Size::Small);
    let built = build::fastwam(&small()).unwrap();
    let text = noise(&[1, cfg.sizes.text_len, cfg.video.text_dim], 9);
    let adapter = built.policy.adapter().with_instruction("a", &text).unwrap();
    let obs = adapter.preprocess(&common::fastwam_obs(0), 0).unwrap();
    let cond = adapter.condition(&obs).unwrap();
    let video = noise(&[1, 16, 3, 4, 8], 3);
    let action = noise(&[1, 8, 7], 4);
    let samples = [BranchSample { tracks: vec![video] }, BranchSample { tracks: vec![action] }];
    let p = adapter.forecast(&samples, &cond, &obs).unwrap().unwrap();
    same_layout(&p, &obs);
    // no proprio prediction: the current state
    assert_eq!(p.get("state").unwrap().to_vec1::<f32>().unwrap(), obs.get("state").unwrap().to_vec1::<f32>().unwrap());
    for camera in ["primary", "wrist"] {
        let (lo, hi) = range(p.get(camera).unwrap());
        assert!(lo >= -1.0 && hi <= 1.0 && hi > lo, "{camera}: [{lo}, {hi}]");
    }
    assert_ne!(
        p.get("primary").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        p.get("wrist").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
}

#[test]
fn motus_predicts_the_last_frame_and_the_final_action() {
    let cfg = build::motus_config(Size::Small);
    let built = build::motus(&small()).unwrap();
    let t5 = noise(&[1, 10, cfg.video.text_dim], 9);
    let adapter = built.policy.adapter().with_instruction("stack the cups", &t5).unwrap();
    let obs = adapter.preprocess(&common::motus_obs(0), 2).unwrap();
    let cond = adapter.condition(&obs).unwrap();
    assert_eq!(cond.cond_latent().dims(), &[1, 8, 1, 4, 4]);
    let action = noise(&[1, 16, 14], 6);
    let samples = [BranchSample { tracks: vec![noise(&[1, 8, 3, 4, 4], 5), action.clone()] }];
    let p = adapter.forecast(&samples, &cond, &obs).unwrap().unwrap();
    same_layout(&p, &obs);
    let (lo, hi) = range(p.get("image").unwrap());
    assert!(lo >= 0.0 && hi <= 1.0 && hi > lo, "[{lo}, {hi}]");
    let last = action.squeeze(0).unwrap().get(15).unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(p.get("state").unwrap().to_vec1::<f32>().unwrap(), last);
}
