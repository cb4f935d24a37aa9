//! The VarBuilder backends: strict reports every problem at once, meta counts without memory,
//! random is deterministic and independent of construction order.

use std::collections::BTreeMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use wamachine_core::checkpoint::{
    build_strict, Checkpoint, CheckpointError, KeyMap, MetaBackend, RandomBackend, StrictBackend, TensorRequest,
};

fn golden(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden").join(rel)
}

/// A safetensors checkpoint of the given F32 tensors (values `100·i + j`), plus a U16 tensor `u16`
/// (no candle dtype) when `with_u16`.
fn checkpoint(tensors: &[(&str, &[usize])], with_u16: bool) -> Checkpoint {
    let mut header = serde_json::Map::new();
    let mut data = Vec::new();
    for (i, (key, shape)) in tensors.iter().enumerate() {
        let n: usize = shape.iter().product();
        let start = data.len();
        data.extend((0..n).flat_map(|j| ((i * 100 + j) as f32).to_le_bytes()));
        header.insert(
            key.to_string(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [start, data.len()]}),
        );
    }
    if with_u16 {
        header.insert(
            "u16".into(),
            serde_json::json!({"dtype": "U16", "shape": [2], "data_offsets": [data.len(), data.len() + 4]}),
        );
        data.extend([0u8; 4]);
    }
    let header = serde_json::to_vec(&header).unwrap();
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header);
    bytes.extend(data);
    Checkpoint::from_bytes("model.safetensors", bytes).unwrap()
}

#[test]
fn strict_collects_every_problem_and_construction_continues() {
    let ckpt = checkpoint(&[("a.weight", &[4, 3]), ("a.bias", &[4]), ("b.weight", &[2, 2]), ("extra.x", &[1])], true);
    let strict = StrictBackend::new(&ckpt);
    let vb = strict.var_builder(DType::F32, &Device::Cpu);
    let a = vb.get((4, 3), "a.weight").unwrap();
    assert_eq!(a.to_vec2::<f32>().unwrap()[1], vec![3., 4., 5.]);
    // problems are answered with placeholders of the requested shape
    assert_eq!(vb.pp("a").get(5, "bias").unwrap().dims(), &[5]);
    assert_eq!(vb.get((7, 9), "z.missing").unwrap().dims(), &[7, 9]);
    assert_eq!(vb.get(2, "u16").unwrap().dims(), &[2]);
    assert_eq!(vb.get((2, 3), "c.missing").unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.);
    drop(vb);

    let err = strict.finish().unwrap_err();
    let CheckpointError::Mismatch { file, problems } = &err else { panic!("{err}") };
    assert_eq!(file, "model.safetensors");
    assert_eq!(problems.len(), 4, "{err}");
    assert!(
        matches!(&problems[0], CheckpointError::MissingKeys { keys, .. } if keys == &["c.missing", "z.missing"]),
        "all missing keys, sorted: {err}"
    );
    assert!(matches!(&problems[1], CheckpointError::ShapeMismatch { key, expected, found, .. }
        if key == "a.bias" && expected == &[5] && found == &[4]));
    assert!(
        matches!(&problems[2], CheckpointError::UnsupportedDtype { key, dtype, .. } if key == "u16" && dtype == "U16")
    );
    assert!(matches!(&problems[3], CheckpointError::UnexpectedKeys { keys, .. } if keys == &["b.weight", "extra.x"]));
    assert_eq!(
        err.to_string(),
        "model.safetensors does not match the model: 2 missing keys: `c.missing`, `z.missing`; \
         shape mismatch for `a.bias`: expected [5], found [4]; unsupported dtype U16 of `u16`; \
         2 unexpected keys: `b.weight`, `extra.x`"
    );
}

#[test]
fn build_strict_builds_a_matching_model_and_casts() {
    let ckpt = checkpoint(&[("lin.weight", &[2, 3]), ("lin.bias", &[2])], false);
    let lin = build_strict(&ckpt, DType::BF16, &Device::Cpu, |vb| candle_nn::linear(3, 2, vb.pp("lin"))).unwrap();
    let y = lin.forward(&Tensor::ones((1, 3), DType::BF16, &Device::Cpu).unwrap()).unwrap();
    assert_eq!(y.dtype(), DType::BF16);
    // rows [0,1,2] and [3,4,5], bias [100, 101]
    assert_eq!(y.to_dtype(DType::F32).unwrap().to_vec2::<f32>().unwrap(), vec![vec![103., 113.]]);

    let err = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb| candle_nn::linear(3, 2, vb.pp("other"))).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("2 missing keys: `other.bias`, `other.weight`"), "{msg}");
    assert!(msg.contains("2 unexpected keys: `lin.bias`, `lin.weight`"), "{msg}");

    let err = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb| -> candle_core::Result<()> {
        vb.get((2, 3), "lin.weight")?;
        vb.get(3, "lin.bias")?;
        candle_core::bail!("constructor failed")
    })
    .unwrap_err();
    assert!(matches!(err, CheckpointError::Mismatch { .. }), "checkpoint problems first: {err}");
    let err = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb| -> candle_core::Result<()> {
        vb.get((2, 3), "lin.weight")?;
        vb.get(2, "lin.bias")?;
        candle_core::bail!("constructor failed")
    })
    .unwrap_err();
    assert!(
        matches!(&err, CheckpointError::Build { source, .. } if source.to_string().contains("constructor failed")),
        "{err}"
    );
    let ckpt = checkpoint(&[], true);
    let err = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb: VarBuilder| -> candle_core::Result<()> {
        vb.get_unchecked("u16")?;
        candle_core::bail!("constructor failed")
    })
    .unwrap_err();
    assert!(
        matches!(&err, CheckpointError::Mismatch { problems, .. }
        if matches!(&problems[0], CheckpointError::UnsupportedDtype { .. })),
        "{err}"
    );
}

#[test]
fn strict_loads_every_golden_key_and_reports_one_missing() {
    let ckpt = Checkpoint::open(golden("cosmos/checkpoint.pt")).unwrap().map(&KeyMap::cosmos_policy()).unwrap();
    let shapes: Vec<(String, Vec<usize>)> =
        ckpt.keys().map(|k| (k.to_string(), ckpt.info(k).unwrap().shape.clone())).collect();
    let loaded = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb| {
        shapes.iter().map(|(k, s)| vb.get(s.as_slice(), k)).collect::<candle_core::Result<Vec<_>>>()
    })
    .unwrap();
    assert_eq!(loaded.len(), 87);

    let err = build_strict(&ckpt, DType::F32, &Device::Cpu, |vb| {
        shapes.iter().skip(1).map(|(k, s)| vb.get(s.as_slice(), k)).collect::<candle_core::Result<Vec<_>>>()
    })
    .unwrap_err();
    assert!(err.to_string().ends_with(&format!("1 unexpected key: `{}`", shapes[0].0)), "{err}");
}

#[test]
fn meta_builds_any_size_for_free_and_counts() {
    let meta = MetaBackend::new();
    let vb = meta.var_builder(DType::BF16, &Device::Cpu);
    // ~11e9 parameters: only possible without allocating them
    let emb = candle_nn::embedding(151_936, 2048, vb.pp("embed_tokens")).unwrap();
    let lin = candle_nn::linear(65_536, 65_536, vb.pp("huge")).unwrap();
    let lin2 = candle_nn::linear_no_bias(65_536, 65_536, vb.pp("huge")).unwrap();
    assert_eq!(emb.embeddings().dims(), &[151_936, 2048]);
    drop((lin, lin2));
    let requests = meta.requests();
    assert_eq!(
        requests,
        BTreeMap::from([
            ("embed_tokens.weight".to_string(), TensorRequest { shape: vec![151_936, 2048], dtype: DType::BF16 }),
            ("huge.bias".to_string(), TensorRequest { shape: vec![65_536], dtype: DType::BF16 }),
            ("huge.weight".to_string(), TensorRequest { shape: vec![65_536, 65_536], dtype: DType::BF16 }),
        ])
    );
    assert_eq!(meta.param_count(), 151_936 * 2048 + 65_536 * 65_536 + 65_536, "a re-requested key counts once");
}

#[test]
fn random_is_deterministic_order_independent_and_follows_the_rule() {
    let keys = [("w.weight", vec![256, 512]), ("n.weight", vec![4096]), ("l.bias", vec![4096]), ("m", vec![1, 6, 64])];
    let draw = |seed: u64, order: &[usize]| -> BTreeMap<&str, Vec<f32>> {
        let vb = RandomBackend::new(seed).var_builder(DType::F32, &Device::Cpu);
        order
            .iter()
            .map(|&i| {
                let (k, s) = &keys[i];
                (*k, vb.get(s.as_slice(), k).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap())
            })
            .collect()
    };
    let a = draw(7, &[0, 1, 2, 3]);
    assert_eq!(a, draw(7, &[3, 2, 1, 0]), "order independent");
    assert_ne!(a["w.weight"], draw(8, &[0])["w.weight"], "seed matters");
    assert_ne!(a["n.weight"], a["l.bias"], "key matters");

    let stats = |v: &[f32]| {
        let n = v.len() as f64;
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        (mean, var.sqrt())
    };
    let (mean, std) = stats(&a["w.weight"]);
    assert!(mean.abs() < 0.003 && (std * 512f64.sqrt() - 1.0).abs() < 0.02, "N(0,1)/sqrt(fan_in): {mean} {std}");
    let (mean, std) = stats(&a["n.weight"]);
    assert!((mean - 1.0).abs() < 0.01 && (std - 0.1).abs() < 0.01, "norm weight 1 + 0.1 z: {mean} {std}");
    let (mean, std) = stats(&a["l.bias"]);
    assert!(mean.abs() < 0.002 && (std - 0.02).abs() < 0.002, "bias 0.02 z: {mean} {std}");
    let (_, std) = stats(&a["m"]);
    assert!((std * 384f64.sqrt() - 1.0).abs() < 0.15, "rank-3 fan_in = 6*64: {std}");

    // dtype on creation; bf16 is the rounded f32 draw; integer dtypes are zeros
    let random = RandomBackend::new(7);
    let bf16 = random.tensor("w.weight", &(256, 512).into(), DType::BF16, &Device::Cpu).unwrap();
    assert_eq!(bf16.dtype(), DType::BF16);
    let f32 = Tensor::from_vec(a["w.weight"].clone(), (256, 512), &Device::Cpu).unwrap();
    let diff = (bf16.to_dtype(DType::F32).unwrap() - f32.to_dtype(DType::BF16).unwrap().to_dtype(DType::F32).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(diff, 0.0);
    let ints = random.tensor("idx", &(3,).into(), DType::I64, &Device::Cpu).unwrap();
    assert_eq!(ints.to_vec1::<i64>().unwrap(), vec![0, 0, 0]);
}
