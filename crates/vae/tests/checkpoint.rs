//! Strict loading of the golden checkpoints through `wamachine_core::checkpoint`: the official
//! `checkpoint.pth` pickle, and errors that name a dropped, reshaped or extra key.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::{build_strict, Checkpoint, CheckpointError, Format, KeyMap};
use wamachine_core::golden::Golden;
use wamachine_vae::{Config, LoadError, WanVae};

fn dir(name: &str) -> String {
    format!("{}/../../tests/golden/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn config(name: &str) -> Config {
    Config::from_golden_json(Golden::open(dir(name)).unwrap().config()).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// The pickle and the safetensors file load strictly and give the same model.
#[test]
fn golden_pickles_load_strictly_and_equal_the_safetensors() {
    for (name, tensors) in [("vae21", 194), ("vae22", 196)] {
        let pth = format!("{}/checkpoint.pth", dir(name));
        let ckpt = Checkpoint::open(&pth).unwrap();
        assert_eq!((ckpt.format(), ckpt.len()), (Format::TorchZip, tensors));
        let cfg = config(name);
        let from_pickle = WanVae::load(&cfg, &pth, DType::F32, &Device::Cpu).unwrap();
        let from_st =
            WanVae::load(&cfg, format!("{}/weights.safetensors", dir(name)), DType::F32, &Device::Cpu).unwrap();
        let golden = Golden::open(dir(name)).unwrap();
        let x = golden.tensor("f1.x").unwrap();
        assert_eq!(flat(&from_pickle.encode(x).unwrap()), flat(&from_st.encode(x).unwrap()), "{name}");
    }
}

fn mismatch_text(err: LoadError) -> String {
    match err {
        LoadError::Checkpoint(e @ CheckpointError::Mismatch { .. }) => e.to_string(),
        other => panic!("expected a key mismatch, got {other}"),
    }
}

#[test]
fn a_dropped_key_is_named() {
    let cfg = config("vae21");
    let ckpt = Checkpoint::open(format!("{}/checkpoint.pth", dir("vae21")))
        .unwrap()
        .map(&KeyMap::new().skip("decoder.head.2.bias", "dropped by the test"))
        .unwrap();
    let err = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb| WanVae::new(&cfg, vb)).err().unwrap();
    let text = err.to_string();
    assert!(text.contains("1 missing key: `decoder.head.2.bias`"), "{text}");
}

#[test]
fn reshaped_and_extra_keys_are_named() {
    let name = "vae22";
    let mut tensors: HashMap<String, Tensor> =
        candle_core::safetensors::load(format!("{}/weights.safetensors", dir(name)), &Device::Cpu).unwrap();
    let key = "encoder.downsamples.1.downsamples.2.time_conv.weight";
    let w = tensors.remove(key).unwrap();
    let (o, i, k, _, _) = w.dims5().unwrap();
    tensors.insert(key.to_string(), w.reshape((o, i, k)).unwrap());
    tensors.insert("decoder.extra.weight".into(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap());
    let path = format!("{}/vae22_edited.safetensors", env!("CARGO_TARGET_TMPDIR"));
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let text = mismatch_text(WanVae::load(&config(name), &path, DType::F32, &Device::Cpu).err().unwrap());
    assert!(
        text.contains(&format!("shape mismatch for `{key}`: expected [{o}, {i}, 3, 1, 1], found [{o}, {i}, 3]")),
        "{text}"
    );
    assert!(text.contains("1 unexpected key: `decoder.extra.weight`"), "{text}");
}

/// A config that does not match the file (Wan2.2 golden weights, Wan2.1 module tree) is a
/// mismatch listing keys, never a silent partial load.
#[test]
fn a_wrong_config_is_a_mismatch() {
    let text = mismatch_text(
        WanVae::load(&config("vae21"), format!("{}/checkpoint.pth", dir("vae22")), DType::F32, &Device::Cpu)
            .err()
            .unwrap(),
    );
    assert!(text.contains("missing key") && text.contains("unexpected key"), "{text}");
}
