//! ψ of each pipeline: the predicted next observation comes from the VAE-decoded predicted
//! frames, in the model-input space of the real observation (same fields, shapes, ranges), and
//! takes the frames and states the specs name.

mod common;

use candle_core::{DType, Device, Tensor};
use wamachine_policy::{tiny, Kit, Pipeline};
use wamachine_stateful::{BranchSample, Observation};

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

#[test]
fn cosmos_predicts_the_generated_frames_and_future_proprio() {
    let cfg = tiny::cosmos_config();
    let mut kit = tiny::cosmos_kit(5, &tiny::cosmos_stats(&cfg.layout)).unwrap();
    let text = kit.embed("pick up the black bowl").unwrap();
    let pipe = kit.pipeline(&text, "pick up the black bowl", true).unwrap();
    let obs = kit.preprocess(&common::cosmos_obs(0), 4).unwrap();
    let (inner, extra) = pipe.encode(&obs).unwrap();
    // the O2A path encodes the 4 conditioning slots only
    assert_eq!(inner.get("latents").unwrap().dims(), &[1, 16, 4, 4, 4]);
    let sample = noise(&[1, 16, 9, 4, 4], 1);
    let p = pipe.forecast(&[BranchSample { tracks: vec![sample.clone()] }], &extra, &obs).unwrap().unwrap();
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
    let q = pipe.forecast(&[BranchSample { tracks: vec![other] }], &extra, &obs).unwrap().unwrap();
    let diff = (q.get("primary").unwrap() - p.get("primary").unwrap()).unwrap().abs().unwrap();
    assert!(diff.max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    // without OR there is no prediction (and the encode is the same)
    let off = kit.pipeline(&text, "pick up the black bowl", false).unwrap();
    let (inner_off, ()) = off.encode(&obs).unwrap();
    let flat = |o: &Observation| o.get("latents").unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(flat(&inner_off), flat(&inner));
    assert!(off.forecast(&[BranchSample { tracks: vec![sample] }], &(), &obs).unwrap().is_none());
}

#[test]
fn fastwam_predicts_the_nearest_decoded_frame_split_into_cameras() {
    let cfg = tiny::fastwam_config();
    let mut kit = tiny::fastwam_kit(5, &tiny::fastwam_stats(&cfg)).unwrap();
    let text = kit.embed("a").unwrap();
    let pipe = kit.pipeline(&text, "a", true).unwrap();
    let obs = kit.preprocess(&common::fastwam_obs(0), 0).unwrap();
    let video = noise(&[1, 16, 3, 4, 8], 3);
    let action = noise(&[1, 8, 7], 4);
    let samples = [BranchSample { tracks: vec![video] }, BranchSample { tracks: vec![action] }];
    let p = pipe.forecast(&samples, &(), &obs).unwrap().unwrap();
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
    let mut kit = tiny::motus(5, wamachine_stateful::Mode::Stateful).unwrap();
    use wamachine_policy::Policy;
    kit.reset("stack the cups").unwrap();
    let pipe = kit.engine().unwrap().model().pipeline();
    let obs = kit.kit().preprocess(&common::motus_obs(0), 2).unwrap();
    let (inner, ()) = pipe.encode(&obs).unwrap();
    assert_eq!(inner.get("latent").unwrap().dims(), &[1, 8, 1, 4, 4]);
    assert_eq!(inner.get("vlm").unwrap().dim(2).unwrap(), 48);
    let action = noise(&[1, 16, 14], 6);
    let samples = [BranchSample { tracks: vec![noise(&[1, 8, 3, 4, 4], 5), action.clone()] }];
    let p = pipe.forecast(&samples, &(), &obs).unwrap().unwrap();
    same_layout(&p, &obs);
    let (lo, hi) = range(p.get("image").unwrap());
    assert!(lo >= 0.0 && hi <= 1.0 && hi > lo, "[{lo}, {hi}]");
    let last = action.squeeze(0).unwrap().get(15).unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(p.get("state").unwrap().to_vec1::<f32>().unwrap(), last);
}
