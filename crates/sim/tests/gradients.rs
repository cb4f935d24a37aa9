//! The training loss is differentiable end to end: backprop through the Cosmos DiT (composed
//! RMSNorm / RoPE / softmax when tracking), the denoiser and the latent injection matches
//! central finite differences on a tiny instance.

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use wamachine_policy::dct::{DctCodec, LatentStats};
use wamachine_sim::demo::{demonstrate, DemoConfig};
use wamachine_sim::tiny::train::{batch, training_target, Trainable};
use wamachine_sim::tiny::TinySpec;
use wamachine_sim::{EpisodeSpec, Expert, Split, TaskConfig, CONTEXT_DIM, CONTEXT_TOKENS};

#[test]
fn backprop_matches_finite_differences() {
    let task = TaskConfig::reacher();
    let tiny = TinySpec {
        block: 8,
        dct_max_order: 1,
        model_channels: 24,
        num_blocks: 2,
        num_heads: 2,
        adaln_lora_dim: 4,
        mlp_ratio: 2.0,
    };
    let cfg = tiny.cosmos_config(&task);
    let dev = Device::Cpu;
    let model = Trainable::new(&cfg, &dev, 1).unwrap();
    // Random non-zero weights everywhere (the adaLN-Zero init would leave most gradients 0).
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut vars: Vec<(String, candle_core::Var)> = model.varmap.data().lock().unwrap().clone().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, v) in &vars {
        let scale = if name.ends_with("norm.weight") { 0.3 } else { 0.25 };
        let base = if name.ends_with("norm.weight") { 1.0 } else { 0.0 };
        let vals: Vec<f32> = (0..v.elem_count()).map(|_| base + scale * rng.sample::<f32, _>(StandardNormal)).collect();
        v.set(&Tensor::from_vec(vals, v.dims(), &dev).unwrap()).unwrap();
    }
    // A batch of two real demonstration samples.
    let stats = LatentStats::identity(cfg.in_channels);
    let codec = DctCodec::new(&cfg, tiny.block, tiny.dct_max_order, task.image_size, stats).unwrap();
    let (samples, _) =
        demonstrate(&task, &DemoConfig::default(), EpisodeSpec::of(Split::Train, 3), &mut Expert::default()).unwrap();
    let picked = [&samples[0], &samples[1]];
    let bufs: Vec<Vec<f32>> = picked.iter().map(|s| training_target(&codec, s)).collect();
    let x0 = batch(&codec, &bufs.iter().map(|b| b.as_slice()).collect::<Vec<_>>(), &dev).unwrap();
    let text: Vec<f32> = picked.iter().flat_map(|s| s.observation.goal.context_tokens()).collect();
    let text = Tensor::from_vec(text, (2, CONTEXT_TOKENS, CONTEXT_DIM), &dev).unwrap();
    let sigma = [5.0, 30.0];
    let eps: Vec<f32> = (0..x0.elem_count()).map(|_| rng.sample::<f32, _>(StandardNormal)).collect();
    let eps = Tensor::from_vec(eps, x0.dims(), &dev).unwrap();
    let loss = || model.losses(&x0, &text, &sigma, &eps).unwrap().0.mean_all().unwrap();
    let grads = loss().backward().unwrap();

    let mut checked = 0;
    for (name, v) in &vars {
        let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        // The coordinate with the largest gradient of every tensor.
        let (i, &gi) = g.iter().enumerate().max_by(|a, b| a.1.abs().total_cmp(&b.1.abs())).unwrap();
        assert!(gi.abs() > 0.0, "{name}: all-zero gradient");
        let orig: Vec<f32> = v.flatten_all().unwrap().to_vec1().unwrap();
        let h = 1e-2f32 * orig[i].abs().max(0.3);
        let at = |delta: f32| {
            let mut w = orig.clone();
            w[i] += delta;
            v.set(&Tensor::from_vec(w, v.dims(), &dev).unwrap()).unwrap();
            loss().to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
        };
        let fd = (at(h) - at(-h)) / (2.0 * h as f64);
        v.set(&Tensor::from_vec(orig, v.dims(), &dev).unwrap()).unwrap();
        let err = (fd - gi as f64).abs();
        assert!(err <= 0.03 * (gi as f64).abs() + 2e-4, "{name}[{i}]: backprop {gi}, finite difference {fd}");
        checked += 1;
    }
    // Every parameter tensor of the DiT was checked (17 per block + the non-block ones).
    assert_eq!(checked, vars.len());
    assert!(checked > 2 * 17);
}
