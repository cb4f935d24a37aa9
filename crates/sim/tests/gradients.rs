//! The training loss is differentiable end to end: backprop through the Cosmos DiT (composed
//! RMSNorm / RoPE / softmax when tracking), the denoiser and the latent injection matches
//! central finite differences on a tiny instance.

mod common;

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use wamachine_policy::dct::{DctCodec, LatentStats};
use wamachine_sim::demo::{demonstrate, DemoConfig};
use wamachine_sim::tiny::train::{batch, training_target, StepBatch, Trainable};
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
    let batch = StepBatch::new(x0, text, &sigma, eps).unwrap();
    let loss = || model.losses(&batch).unwrap().0.mean_all().unwrap();
    let checked = common::check_gradients(&vars, loss);
    // every parameter tensor of the DiT: 17 per block and the non-block ones
    assert!(checked > 2 * 17);
}
