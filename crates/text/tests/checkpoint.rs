//! Strict loading of the umT5 golden checkpoints through `wamachine_core::checkpoint`: Wan's
//! `torch.save` pickle `wan_checkpoint.pth`, and errors that name a dropped, reshaped or extra key.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, Format, KeyMap};
use wamachine_core::golden::Golden;
use wamachine_text::{Config, LoadError, Umt5Encoder};

fn dir() -> String {
    format!("{}/../../tests/golden/umt5", env!("CARGO_MANIFEST_DIR"))
}

fn config() -> Config {
    Config::from_golden_json(Golden::open_with(dir(), "wan_io.safetensors").unwrap().config()).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// 1 embedding + 3 layers × 10 tensors + the final norm.
const TENSORS: usize = 1 + 3 * 10 + 1;

/// The pickle and the safetensors file hold the same keys and give the same model.
#[test]
fn wan_pickle_loads_strictly_and_equals_the_safetensors() {
    let pth = format!("{}/wan_checkpoint.pth", dir());
    let ckpt = Checkpoint::open(&pth).unwrap();
    assert_eq!((ckpt.format(), ckpt.len()), (Format::TorchZip, TENSORS));
    let st = Checkpoint::open(format!("{}/wan_weights.safetensors", dir())).unwrap();
    assert_eq!((st.format(), ckpt.keys().collect::<Vec<_>>()), (Format::Safetensors, st.keys().collect::<Vec<_>>()));
    let cfg = config();
    let from_pickle = Umt5Encoder::load(&cfg, &pth, DType::F32, &Device::Cpu).unwrap();
    let from_st =
        Umt5Encoder::load(&cfg, format!("{}/wan_weights.safetensors", dir()), DType::F32, &Device::Cpu).unwrap();
    let golden = Golden::open_with(dir(), "wan_io.safetensors").unwrap();
    let (ids, mask) = (golden.tensor("input_ids").unwrap(), golden.tensor("attention_mask").unwrap());
    assert_eq!(flat(&from_pickle.forward(ids, Some(mask)).unwrap()), flat(&from_st.forward(ids, Some(mask)).unwrap()));
}

fn mismatch_text(err: LoadError) -> String {
    match err {
        LoadError::Checkpoint(e @ CheckpointError::Mismatch { .. }) => e.to_string(),
        other => panic!("expected a key mismatch, got {other}"),
    }
}

#[test]
fn a_dropped_key_is_named() {
    let cfg = config();
    let ckpt = Checkpoint::open(format!("{}/wan_checkpoint.pth", dir()))
        .unwrap()
        .map(&KeyMap::new().skip("blocks.2.pos_embedding.embedding.weight", "dropped by the test"))
        .unwrap();
    let err = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb| Umt5Encoder::new(&cfg, vb)).err().unwrap();
    let text = err.to_string();
    assert!(text.contains("1 missing key: `blocks.2.pos_embedding.embedding.weight`"), "{text}");
}

/// A reshaped FFN weight and a stray shared position table (classic T5 layout) are both named.
#[test]
fn reshaped_and_extra_keys_are_named() {
    let mut tensors: HashMap<String, Tensor> =
        candle_core::safetensors::load(format!("{}/wan_weights.safetensors", dir()), &Device::Cpu).unwrap();
    let key = "blocks.1.ffn.fc1.weight";
    let w = tensors.remove(key).unwrap();
    tensors.insert(key.to_string(), w.t().unwrap().contiguous().unwrap());
    tensors.insert("pos_embedding.embedding.weight".into(), Tensor::zeros((32, 4), DType::F32, &Device::Cpu).unwrap());
    let path = format!("{}/umt5_edited.safetensors", env!("CARGO_TARGET_TMPDIR"));
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let text = mismatch_text(Umt5Encoder::load(&config(), &path, DType::F32, &Device::Cpu).err().unwrap());
    assert!(text.contains(&format!("shape mismatch for `{key}`: expected [128, 64], found [64, 128]")), "{text}");
    assert!(text.contains("1 unexpected key: `pos_embedding.embedding.weight`"), "{text}");
}

/// A config with another layer count is a mismatch listing the keys, never a partial load.
#[test]
fn a_wrong_config_is_a_mismatch() {
    let mut cfg = config();
    cfg.num_layers = 2;
    let text = mismatch_text(
        Umt5Encoder::load(&cfg, format!("{}/wan_checkpoint.pth", dir()), DType::F32, &Device::Cpu).err().unwrap(),
    );
    assert!(text.contains("10 unexpected keys: `blocks.2.attn.k.weight`"), "{text}");
    cfg.num_layers = 4;
    let text = mismatch_text(
        Umt5Encoder::load(&cfg, format!("{}/wan_checkpoint.pth", dir()), DType::F32, &Device::Cpu).err().unwrap(),
    );
    assert!(text.contains("10 missing keys: `blocks.3.attn.k.weight`"), "{text}");
}

#[test]
fn f16_is_refused() {
    let err = Umt5Encoder::load(&config(), format!("{}/wan_checkpoint.pth", dir()), DType::F16, &Device::Cpu).err();
    assert!(matches!(err, Some(LoadError::Dtype(DType::F16))));
}
