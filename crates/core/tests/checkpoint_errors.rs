//! Bad and unusual files, built on the fly: every error kind of the readers and key maps.

use std::io::{Cursor, Write};
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use wamachine_core::checkpoint::{Checkpoint, CheckpointError, KeyMap, StoredDtype};
use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, ZipWriter};

fn golden(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/golden").join(rel)
}

/// A minimal pickle writer producing what `torch.save` writes (protocol 2).
struct Pkl(Vec<u8>);

impl Pkl {
    fn new() -> Self {
        Pkl(vec![0x80, 2])
    }
    fn op(mut self, bytes: &[u8]) -> Self {
        self.0.extend_from_slice(bytes);
        self
    }
    fn str(self, s: &str) -> Self {
        self.op(b"X").op(&(s.len() as u32).to_le_bytes()).op(s.as_bytes())
    }
    fn int(self, i: i32) -> Self {
        self.op(b"J").op(&i.to_le_bytes())
    }
    fn global(self, module: &str, name: &str) -> Self {
        self.op(b"c").op(module.as_bytes()).op(b"\n").op(name.as_bytes()).op(b"\n")
    }
    fn ints(self, values: &[usize]) -> Self {
        values.iter().fold(self.op(b"("), |p, &v| p.int(v as i32)).op(b"t")
    }
    /// `_rebuild_tensor_v2(storage(class, key, numel), offset, shape, stride, False, OrderedDict())`
    fn tensor(self, class: &str, key: &str, numel: usize, offset: usize, shape: &[usize], stride: &[usize]) -> Self {
        self.global("torch._utils", "_rebuild_tensor_v2")
            .op(b"((")
            .str("storage")
            .global("torch", class)
            .str(key)
            .str("cpu")
            .int(numel as i32)
            .op(b"tQ")
            .int(offset as i32)
            .ints(shape)
            .ints(stride)
            .op(b"\x89")
            .global("collections", "OrderedDict")
            .op(b")Rt")
            .op(b"R")
    }
    /// A dict literal: `{` MARK (entries) SETITEMS.
    fn dict(self, entries: impl FnOnce(Self) -> Self) -> Self {
        entries(self.op(b"}(")).op(b"u")
    }
    fn stop(self) -> Vec<u8> {
        self.op(b".").0
    }
}

/// A torch.save-style zip archive with the given records under `archive/`.
fn torch_zip(pickle: &[u8], storages: &[(&str, Vec<u8>)]) -> Vec<u8> {
    let mut records: Vec<(String, Vec<u8>)> =
        vec![("archive/data.pkl".into(), pickle.to_vec()), ("archive/byteorder".into(), b"little".to_vec())];
    records.extend(storages.iter().map(|(k, v)| (format!("archive/data/{k}"), v.clone())));
    records.push(("archive/version".into(), b"3\n".to_vec()));
    zip_of(&records)
}

fn zip_of(records: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut zip = ZipWriter::new(Cursor::new(Vec::new()));
    let options = SimpleFileOptions::default().compression_method(CompressionMethod::Stored);
    for (name, bytes) in records {
        zip.start_file(name, options).unwrap();
        zip.write_all(bytes).unwrap();
    }
    zip.finish().unwrap().into_inner()
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn open(bytes: Vec<u8>) -> Result<Checkpoint, CheckpointError> {
    Checkpoint::from_bytes("test.pt", bytes)
}

/// `{"w": FloatStorage "0" [2, 3]}` with values 0..6.
fn one_tensor(shape: &[usize], stride: &[usize]) -> Vec<u8> {
    let pkl = Pkl::new().dict(|p| p.str("w").tensor("FloatStorage", "0", 6, 0, shape, stride)).stop();
    torch_zip(&pkl, &[("0", f32_bytes(&[0., 1., 2., 3., 4., 5.]))])
}

#[test]
fn the_builder_writes_readable_torch_files() {
    let ckpt = open(one_tensor(&[2, 3], &[3, 1])).unwrap();
    let w = ckpt.get("w", &Device::Cpu).unwrap();
    assert_eq!(w.to_vec2::<f32>().unwrap(), vec![vec![0., 1., 2.], vec![3., 4., 5.]]);
}

#[test]
fn storage_types_map_to_candle_dtypes() {
    let cases: [(&str, usize, DType, Vec<u8>); 8] = [
        ("DoubleStorage", 8, DType::F64, 1.5f64.to_le_bytes().to_vec()),
        ("FloatStorage", 4, DType::F32, 1.5f32.to_le_bytes().to_vec()),
        ("HalfStorage", 2, DType::F16, half::f16::from_f32(1.5).to_le_bytes().to_vec()),
        ("BFloat16Storage", 2, DType::BF16, half::bf16::from_f32(1.5).to_le_bytes().to_vec()),
        ("LongStorage", 8, DType::I64, (-3i64).to_le_bytes().to_vec()),
        ("IntStorage", 4, DType::I32, (-3i32).to_le_bytes().to_vec()),
        ("ByteStorage", 1, DType::U8, vec![7]),
        ("BoolStorage", 1, DType::U8, vec![1]),
    ];
    for (class, size, dtype, bytes) in cases {
        assert_eq!(bytes.len(), size);
        let pkl = Pkl::new().dict(|p| p.str("x").tensor(class, "0", 1, 0, &[], &[])).stop();
        let ckpt = open(torch_zip(&pkl, &[("0", bytes.clone())])).unwrap();
        assert_eq!(ckpt.info("x").unwrap().dtype, StoredDtype::Candle(dtype), "{class}");
        let t = ckpt.get("x", &Device::Cpu).unwrap();
        assert_eq!((t.dtype(), t.dims()), (dtype, &[][..]), "{class}: 0-dim scalar");
        assert_eq!(ckpt.raw_bytes("x").unwrap(), bytes, "{class}");
    }
}

#[test]
fn offsets_and_parameter_wrappers_are_followed() {
    // w2 = storage[2..6] viewed [2, 2]; p = Parameter(w); s = _rebuild_from_type_v2(rebuild, Tensor, args, {})
    let pkl = Pkl::new()
        .dict(|p| {
            let p = p.str("w2").tensor("FloatStorage", "0", 6, 2, &[2, 2], &[2, 1]);
            let p = p.str("p").global("torch._utils", "_rebuild_parameter").op(b"(");
            let p = p.tensor("FloatStorage", "0", 6, 0, &[3], &[1]).op(b"\x88").global("collections", "OrderedDict");
            let p = p.op(b")Rt").op(b"R");
            p.str("s")
                .global("torch._tensor", "_rebuild_from_type_v2")
                .op(b"(")
                .global("torch._utils", "_rebuild_tensor_v2")
                .global("torch", "Tensor")
                .op(b"((")
                .str("storage")
                .global("torch", "FloatStorage")
                .str("0")
                .str("cpu")
                .int(6)
                .op(b"tQ")
                .int(5)
                .ints(&[1])
                .ints(&[1])
                .op(b"\x89")
                .global("collections", "OrderedDict")
                .op(b")Rt}tR")
        })
        .stop();
    let ckpt = open(torch_zip(&pkl, &[("0", f32_bytes(&[0., 1., 2., 3., 4., 5.]))])).unwrap();
    let get = |k: &str| ckpt.get(k, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(get("w2"), vec![2., 3., 4., 5.]);
    assert_eq!(get("p"), vec![0., 1., 2.]);
    assert_eq!(get("s"), vec![5.]);
}

#[test]
fn random_bytes_are_not_a_checkpoint() {
    let mut state = 0x1234_5678u32;
    let bytes: Vec<u8> = (0..4096)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 24) as u8
        })
        .collect();
    let err = open(bytes).unwrap_err();
    assert!(matches!(err, CheckpointError::NotACheckpoint { .. }), "{err}");
    assert!(err.to_string().contains("4096 bytes starting with"), "{err}");
}

#[test]
fn truncated_safetensors_is_corrupt() {
    let bytes = std::fs::read(golden("umt5/wan_weights.safetensors")).unwrap();
    for cut in [bytes.len() - 1, bytes.len() / 2, 200] {
        let err = open(bytes[..cut].to_vec()).unwrap_err();
        assert!(matches!(err, CheckpointError::Corrupt { .. }), "cut at {cut}: {err}");
        assert!(err.to_string().contains("safetensors header"), "{err}");
    }
}

#[test]
fn truncated_zip_is_corrupt() {
    let bytes = std::fs::read(golden("umt5/wan_checkpoint.pth")).unwrap();
    for cut in [bytes.len() - 10, bytes.len() / 2, 100] {
        let err = open(bytes[..cut].to_vec()).unwrap_err();
        assert!(matches!(err, CheckpointError::Corrupt { .. }), "cut at {cut}: {err}");
        assert!(err.to_string().contains("zip"), "{err}");
    }
}

#[test]
fn zip_without_data_pkl_is_not_a_checkpoint() {
    let bytes = zip_of(&[("model/weights.bin".into(), vec![1, 2, 3]), ("README".into(), b"hi".to_vec())]);
    let err = open(bytes).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::NotACheckpoint { looks_like, .. }
        if looks_like.contains("without `<archive>/data.pkl`") && looks_like.contains("model/weights.bin")),
        "{err}"
    );
}

#[test]
fn pickle_referencing_a_missing_storage_record_is_corrupt() {
    let pkl = Pkl::new()
        .dict(|p| {
            p.str("a").tensor("FloatStorage", "0", 1, 0, &[1], &[1]).str("b").tensor(
                "FloatStorage",
                "7",
                1,
                0,
                &[1],
                &[1],
            )
        })
        .stop();
    let err = open(torch_zip(&pkl, &[("0", f32_bytes(&[1.]))])).unwrap_err();
    assert!(matches!(err, CheckpointError::Corrupt { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("tensor `b`") && msg.contains("`archive/data/7`, which is missing"), "{msg}");
}

#[test]
fn views_outside_their_storage_are_corrupt() {
    // view past the storage's declared elements
    let pkl = Pkl::new().dict(|p| p.str("w").tensor("FloatStorage", "0", 6, 4, &[2, 2], &[2, 1])).stop();
    let err = open(torch_zip(&pkl, &[("0", f32_bytes(&[0.; 6]))])).unwrap_err();
    assert!(err.to_string().contains("exceeds its storage of 6 elements"), "{err}");
    // storage record shorter than the declared elements
    let pkl = Pkl::new().dict(|p| p.str("w").tensor("FloatStorage", "0", 6, 0, &[6], &[1])).stop();
    let err = open(torch_zip(&pkl, &[("0", f32_bytes(&[0.; 5]))])).unwrap_err();
    assert!(err.to_string().contains("holds 20 bytes"), "{err}");
}

#[test]
fn non_contiguous_tensors_are_refused_when_read() {
    let ckpt = open(one_tensor(&[3, 2], &[1, 3])).unwrap();
    let err = ckpt.get("w", &Device::Cpu).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::NonContiguous { key, shape, stride, .. }
            if key == "w" && shape == &[3, 2] && stride == &[1, 3]),
        "{err}"
    );
    assert!(err.to_string().contains("not contiguous"), "{err}");
}

#[test]
fn unsupported_storage_types_are_typed_errors() {
    let pkl = Pkl::new()
        .dict(|p| {
            p.str("c").tensor("ComplexFloatStorage", "0", 1, 0, &[1], &[1]).str("q").tensor(
                "QuaternionStorage",
                "1",
                1,
                0,
                &[1],
                &[1],
            )
        })
        .stop();
    let ckpt = open(torch_zip(&pkl, &[("0", vec![0; 8]), ("1", vec![0; 16])])).unwrap();
    assert_eq!(ckpt.info("c").unwrap().dtype, StoredDtype::Unsupported("ComplexFloatStorage".into()));
    for (key, dtype) in [("c", "ComplexFloatStorage"), ("q", "QuaternionStorage")] {
        let err = ckpt.get(key, &Device::Cpu).unwrap_err();
        assert!(
            matches!(&err, CheckpointError::UnsupportedDtype { key: k, dtype: d, .. } if k == key && d == dtype),
            "{err}"
        );
    }
    // safetensors: U16 and C64 have no candle dtype, BOOL reads as U8
    let header = br#"{"u":{"dtype":"U16","shape":[2],"data_offsets":[0,4]},"b":{"dtype":"BOOL","shape":[2],"data_offsets":[4,6]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header);
    bytes.extend_from_slice(&[1, 0, 2, 0, 1, 0]);
    let ckpt = open(bytes).unwrap();
    assert_eq!(ckpt.info("u").unwrap().dtype, StoredDtype::Unsupported("U16".into()));
    assert!(matches!(ckpt.get("u", &Device::Cpu), Err(CheckpointError::UnsupportedDtype { .. })));
    assert_eq!(ckpt.get("b", &Device::Cpu).unwrap().to_vec1::<u8>().unwrap(), vec![1, 0]);
}

#[test]
fn quantized_tensors_and_big_endian_files_are_unsupported() {
    let pkl = Pkl::new().dict(|p| p.str("q").global("torch._utils", "_rebuild_qtensor").op(b")R")).stop();
    let err = open(torch_zip(&pkl, &[])).unwrap_err();
    assert!(
        matches!(err, CheckpointError::Unsupported { .. }) && err.to_string().contains("_rebuild_qtensor"),
        "{err}"
    );

    let pkl = Pkl::new().op(b"}").stop();
    let mut records = vec![("archive/data.pkl".to_string(), pkl), ("archive/byteorder".to_string(), b"big".to_vec())];
    let err = open(zip_of(&records)).unwrap_err();
    assert!(err.to_string().contains("byte order \"big\""), "{err}");
    records.pop();
    assert!(open(zip_of(&records)).unwrap().is_empty(), "no byteorder record = little-endian");
}

#[test]
fn non_tensor_values_are_skipped_and_structure_errors_reported() {
    // ints, strings, torch.Size and non-string keys are skipped with a reason
    let pkl = Pkl::new()
        .dict(|p| {
            p.str("n")
                .int(3)
                .str("s")
                .str("x")
                .str("size")
                .global("torch", "Size")
                .ints(&[2])
                .op(b"\x85R")
                .op(b"\x88")
                .int(1)
        })
        .stop();
    let ckpt = open(torch_zip(&pkl, &[])).unwrap();
    let skipped: Vec<(&str, &str)> = ckpt.skipped().iter().map(|s| (s.key.as_str(), s.reason.as_str())).collect();
    assert_eq!(
        skipped,
        vec![
            ("<bool True>", "dict key is not a string"),
            ("n", "not a tensor (int 3)"),
            ("s", "not a tensor (str \"x\")"),
            ("size", "not a tensor (a `torch.Size` object)"),
        ]
    );

    // a nested dict and a dotted key that flatten to the same name
    let pkl = Pkl::new()
        .dict(|p| {
            let p = p.str("a").dict(|p| p.str("b").tensor("FloatStorage", "0", 1, 0, &[1], &[1]));
            p.str("a.b").tensor("FloatStorage", "0", 1, 0, &[1], &[1])
        })
        .stop();
    let err = open(torch_zip(&pkl, &[("0", f32_bytes(&[1.]))])).unwrap_err();
    assert!(err.to_string().contains("flatten to the key `a.b`"), "{err}");

    // the top-level object must be a dict
    let pkl = Pkl::new().op(b"]").stop();
    let err = open(torch_zip(&pkl, &[])).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::NotACheckpoint { looks_like, .. } if looks_like.contains("a list of 0")),
        "{err}"
    );

    // garbage pickle
    let err = open(torch_zip(b"\x80\x02}\xff", &[])).unwrap_err();
    assert!(matches!(err, CheckpointError::Corrupt { .. }) && err.to_string().contains("archive/data.pkl"), "{err}");
}

#[test]
fn aliases_must_share_storage_in_torch_files() {
    let map = KeyMap::new().alias("alias.", "canon.");
    let storages = [("0", f32_bytes(&[1., 2.])), ("1", f32_bytes(&[1., 2.]))];
    // the same tensor object (memo), and a second tensor object on the same storage: collapsed
    let pkl = Pkl::new()
        .dict(|p| {
            p.str("canon.w")
                .tensor("FloatStorage", "0", 2, 0, &[2], &[1])
                .op(b"q\x07")
                .str("alias.w")
                .op(b"h\x07")
                .str("alias.v")
                .tensor("FloatStorage", "0", 2, 0, &[2], &[1])
                .str("canon.v")
                .tensor("FloatStorage", "0", 2, 0, &[2], &[1])
        })
        .stop();
    let ckpt = open(torch_zip(&pkl, &storages)).unwrap().map(&map).unwrap();
    assert_eq!(ckpt.keys().collect::<Vec<_>>(), vec!["canon.v", "canon.w"]);
    assert_eq!(ckpt.aliases().len(), 2);

    // equal values in another storage record are not an alias
    let pkl = Pkl::new()
        .dict(|p| {
            p.str("canon.w").tensor("FloatStorage", "0", 2, 0, &[2], &[1]).str("alias.w").tensor(
                "FloatStorage",
                "1",
                2,
                0,
                &[2],
                &[1],
            )
        })
        .stop();
    let err = open(torch_zip(&pkl, &storages)).unwrap().map(&map).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::AliasNotShared { alias, canonical, .. } if alias == "alias.w" && canonical == "canon.w"),
        "{err}"
    );
    assert!(err.to_string().contains("storage record `1`"), "{err}");

    // same record, other offset
    let pkl = Pkl::new()
        .dict(|p| {
            p.str("canon.w").tensor("FloatStorage", "0", 2, 0, &[1], &[1]).str("alias.w").tensor(
                "FloatStorage",
                "0",
                2,
                1,
                &[1],
                &[1],
            )
        })
        .stop();
    assert!(matches!(open(torch_zip(&pkl, &storages)).unwrap().map(&map), Err(CheckpointError::AliasNotShared { .. })));
}

#[test]
fn aliases_must_be_bitwise_equal_in_safetensors() {
    let map = KeyMap::new().alias("alias.", "canon.");
    let safetensors = |alias: &[f32]| {
        let a = Tensor::new(&[1f32, 2.], &Device::Cpu).unwrap();
        let b = Tensor::new(alias, &Device::Cpu).unwrap();
        safetensors::serialize([("canon.w", &a), ("alias.w", &b)], None).unwrap()
    };
    let ckpt = open(safetensors(&[1., 2.])).unwrap().map(&map).unwrap();
    assert_eq!(ckpt.keys().collect::<Vec<_>>(), vec!["canon.w"]);
    let err = open(safetensors(&[1., 2.5])).unwrap().map(&map).unwrap_err();
    assert!(matches!(&err, CheckpointError::AliasNotShared { why, .. } if why.contains("bytes differ")), "{err}");
    let err = open(safetensors(&[1.])).unwrap().map(&map).unwrap_err();
    assert!(matches!(err, CheckpointError::AliasNotShared { .. }), "shape differs: {err}");
}

#[test]
fn selecting_a_missing_sub_dict_lists_what_exists() {
    let ckpt = Checkpoint::open(golden("fastwam/checkpoint.pt")).unwrap();
    let err = ckpt.map(&KeyMap::cosmos_policy()).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::SubDictNotFound { prefix, available, .. }
            if prefix == "net" && available == &["mot", "proprio_encoder"]),
        "{err}"
    );
    assert!(err.to_string().contains("(top-level names: `mot`, `proprio_encoder`)"), "{err}");
}

#[test]
fn io_errors_name_the_path() {
    let err = Checkpoint::open("/nonexistent/ckpt.pt").unwrap_err();
    assert!(
        matches!(err, CheckpointError::Io { .. }) && err.to_string().starts_with("/nonexistent/ckpt.pt: "),
        "{err}"
    );
    let err = Checkpoint::open(golden("cosmos")).unwrap_err();
    assert!(matches!(&err, CheckpointError::NotACheckpoint { looks_like, .. } if looks_like == "a directory"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.safetensors");
    std::fs::write(&empty, b"").unwrap();
    let err = Checkpoint::open(&empty).unwrap_err();
    assert!(err.to_string().ends_with("an empty file"), "{err}");
}

#[test]
fn state_dict_metadata_set_by_build_is_not_an_entry() {
    // what `torch.save(module.state_dict())` writes: OrderedDict() filled by SETITEMS, then BUILD
    // sets the `_metadata` attribute (an OrderedDict of per-module versions)
    let pkl = Pkl::new()
        .global("collections", "OrderedDict")
        .op(b")R")
        .op(b"(")
        .str("w")
        .tensor("FloatStorage", "0", 6, 0, &[6], &[1])
        .op(b"u")
        .op(b"}(")
        .str("_metadata")
        .global("collections", "OrderedDict")
        .op(b")R(")
        .str("")
        .op(b"}(")
        .str("version")
        .int(1)
        .op(b"uuub")
        .stop();
    let ckpt = open(torch_zip(&pkl, &[("0", f32_bytes(&[0.; 6]))])).unwrap();
    assert_eq!(ckpt.keys().collect::<Vec<_>>(), vec!["w"]);
    assert!(ckpt.skipped().is_empty(), "{:?}", ckpt.skipped());
}
