//! Index of a `torch.save` zip archive (PyTorch ≥ 1.6): `<archive>/data.pkl` holds the object
//! tree, `<archive>/data/<key>` the raw bytes of each storage.
//!
//! The pickle is walked, not executed: nested dicts are flattened to dotted keys, tensors are
//! recognised by their rebuild call (`torch._utils._rebuild_tensor_v2`, wrapped by
//! `_rebuild_parameter[_with_state]` or `torch._tensor._rebuild_from_type_v2`), every other value
//! (ints, strings, `torch.Size`, ...) is recorded as skipped. Each tensor keeps its storage
//! identity (record, byte offset, strides) so entries that alias one storage can be recognised.
//! No tensor bytes are read here; they stay in the memory-mapped file until asked for.

use std::collections::HashMap;
use std::io::Cursor;

use candle_core::DType;
use zip::{CompressionMethod, ZipArchive};

use super::error::CheckpointError;
use super::file::{Entry, Location, RawIndex, Skipped, StoredDtype, TensorInfo};
use super::pickle::{Id, Obj, Pickle};

/// Deepest dict nesting accepted (real files use 2–3 levels).
const MAX_DEPTH: usize = 64;

/// One record of the archive.
struct Record {
    start: usize,
    len: usize,
    compression: CompressionMethod,
}

/// The records of the archive, by name.
struct Archive<'d> {
    file: &'d str,
    data: &'d [u8],
    records: HashMap<String, Record>,
}

impl<'d> Archive<'d> {
    fn open(file: &'d str, data: &'d [u8]) -> Result<Self, CheckpointError> {
        let corrupt = |what: String| CheckpointError::Corrupt { file: file.to_string(), what };
        let mut zip =
            ZipArchive::new(Cursor::new(data)).map_err(|e| corrupt(format!("zip archive: {e} (truncated?)")))?;
        let mut records = HashMap::new();
        for i in 0..zip.len() {
            let entry = zip.by_index_raw(i).map_err(|e| corrupt(format!("zip record {i}: {e}")))?;
            let name = entry.name().map_err(|e| corrupt(format!("zip record {i}: {e}")))?.into_owned();
            let start = entry
                .data_start()
                .and_then(|s| usize::try_from(s).ok())
                .ok_or_else(|| corrupt(format!("zip record `{name}` has no data offset")))?;
            let len = usize::try_from(entry.compressed_size())
                .ok()
                .filter(|&len| start.checked_add(len).is_some_and(|end| end <= data.len()))
                .ok_or_else(|| corrupt(format!("zip record `{name}` extends past the end of the file")))?;
            let compression = entry.compression();
            records.insert(name, Record { start, len, compression });
        }
        Ok(Self { file, data, records })
    }

    /// The `<archive>/` prefix of the single `<archive>/data.pkl` record.
    fn prefix(&self) -> Result<String, CheckpointError> {
        let mut pickles: Vec<&str> = self
            .records
            .keys()
            .filter(|name| name.strip_suffix("/data.pkl").is_some_and(|dir| !dir.is_empty() && !dir.contains('/')))
            .map(String::as_str)
            .collect();
        pickles.sort_unstable();
        match pickles.as_slice() {
            [one] => Ok(one.trim_end_matches("data.pkl").to_string()),
            [] => {
                let mut names: Vec<&str> = self.records.keys().map(String::as_str).collect();
                names.sort_unstable();
                let more = if names.len() > 5 { ", ..." } else { "" };
                Err(CheckpointError::NotACheckpoint {
                    file: self.file.to_string(),
                    looks_like: format!(
                        "a zip archive without `<archive>/data.pkl` ({} records: {}{more})",
                        names.len(),
                        names[..names.len().min(5)].join(", "),
                    ),
                })
            }
            several => Err(CheckpointError::Corrupt {
                file: self.file.to_string(),
                what: format!("several data.pkl records: {}", several.join(", ")),
            }),
        }
    }

    /// The bytes of an uncompressed record.
    fn stored(&self, name: &str) -> Result<Option<&'d [u8]>, CheckpointError> {
        let Some(record) = self.records.get(name) else {
            return Ok(None);
        };
        if record.compression != CompressionMethod::Stored {
            return Err(CheckpointError::Unsupported {
                file: self.file.to_string(),
                what: format!(
                    "record `{name}` is compressed ({}); torch.save writes uncompressed records",
                    record.compression
                ),
            });
        }
        Ok(Some(&self.data[record.start..record.start + record.len]))
    }
}

/// Indexes the zip archive `data` (the whole file).
pub(crate) fn index(file: &str, data: &[u8]) -> Result<RawIndex, CheckpointError> {
    let corrupt = |what: String| CheckpointError::Corrupt { file: file.to_string(), what };
    let archive = Archive::open(file, data)?;
    let prefix = archive.prefix()?;

    if let Some(order) = archive.stored(&format!("{prefix}byteorder"))? {
        if order != b"little" {
            return Err(CheckpointError::Unsupported {
                file: file.to_string(),
                what: format!("byte order {:?} (only little-endian files are read)", String::from_utf8_lossy(order)),
            });
        }
    }

    let pkl_name = format!("{prefix}data.pkl");
    let pkl = archive.stored(&pkl_name)?.unwrap_or_default();
    let pickle = Pickle::parse(pkl).map_err(|e| corrupt(format!("{pkl_name}: {e}")))?;
    let Obj::Dict(_) = pickle.get(pickle.root) else {
        return Err(CheckpointError::NotACheckpoint {
            file: file.to_string(),
            looks_like: format!(
                "a torch.save file whose top-level object is {}, not a dict of tensors",
                pickle.describe(pickle.root)
            ),
        });
    };

    let mut leaves = Vec::new();
    let mut skipped = Vec::new();
    let mut walk = Walk {
        pickle: &pickle,
        leaves: &mut leaves,
        skipped: &mut skipped,
        path: Vec::new(),
        budget: pickle.objs.len(),
    };
    walk.dict(pickle.root, "").map_err(|e| corrupt(format!("{pkl_name}: {e}")))?;

    let mut entries = Vec::with_capacity(leaves.len());
    for (key, id) in leaves {
        match tensor(&pickle, id, 0) {
            Ok(Some(args)) => {
                let entry = view(&pickle, args, &key, &prefix, &archive).map_err(|bad| bad.into_error(file, &key))?;
                entries.push(entry);
            }
            Ok(None) => skipped.push(Skipped { key, reason: format!("not a tensor ({})", pickle.describe(id)) }),
            Err(bad) => return Err(bad.into_error(file, &key)),
        }
    }
    Ok(RawIndex { entries, skipped })
}

/// Why a tensor entry cannot be indexed.
enum Bad {
    Corrupt(String),
    Unsupported(String),
    Stored(CheckpointError),
}

impl Bad {
    fn into_error(self, file: &str, key: &str) -> CheckpointError {
        match self {
            Bad::Corrupt(what) => {
                CheckpointError::Corrupt { file: file.to_string(), what: format!("tensor `{key}`: {what}") }
            }
            Bad::Unsupported(what) => {
                CheckpointError::Unsupported { file: file.to_string(), what: format!("tensor `{key}`: {what}") }
            }
            Bad::Stored(err) => err,
        }
    }
}

/// Flattens nested dicts into `(dotted key, value)` leaves.
struct Walk<'p, 'o> {
    pickle: &'p Pickle,
    leaves: &'o mut Vec<(String, Id)>,
    skipped: &'o mut Vec<Skipped>,
    /// The dicts being walked (cycle detection).
    path: Vec<Id>,
    /// Leaves still allowed: bounds the expansion of dicts shared between several parents.
    budget: usize,
}

impl Walk<'_, '_> {
    fn dict(&mut self, id: Id, prefix: &str) -> Result<(), String> {
        if self.path.len() >= MAX_DEPTH {
            return Err(format!("dicts nested deeper than {MAX_DEPTH} levels at `{prefix}`"));
        }
        if self.path.contains(&id) {
            return Err(format!("the dict at `{prefix}` contains itself"));
        }
        let Obj::Dict(items) = self.pickle.get(id) else {
            return Ok(());
        };
        self.path.push(id);
        for &(k, v) in items {
            self.budget = self
                .budget
                .checked_sub(1)
                .ok_or("shared sub-dicts expand to more entries than the pickle has objects")?;
            let name = match self.pickle.get(k) {
                Obj::Str(s) => s.clone(),
                Obj::Int(i) => i.to_string(),
                _ => {
                    self.skipped.push(Skipped {
                        key: format!("{prefix}<{}>", self.pickle.describe(k)),
                        reason: "dict key is not a string".into(),
                    });
                    continue;
                }
            };
            let key = format!("{prefix}{name}");
            match self.pickle.get(v) {
                Obj::Dict(_) => self.dict(v, &format!("{key}."))?,
                _ => self.leaves.push((key, v)),
            }
        }
        self.path.pop();
        Ok(())
    }
}

/// If `id` is a tensor, the argument tuple of its `_rebuild_tensor_v2` call.
fn tensor(p: &Pickle, id: Id, depth: usize) -> Result<Option<Id>, Bad> {
    let Obj::Call { callable, args } = p.get(id) else {
        return Ok(None);
    };
    call(p, *callable, *args, depth)
}

fn call(p: &Pickle, callable: Id, args: Id, depth: usize) -> Result<Option<Id>, Bad> {
    let Some((module, name)) = p.global(callable) else {
        return Ok(None);
    };
    if depth > 8 {
        return Err(Bad::Corrupt("tensor rebuild calls nested too deep".into()));
    }
    let arg = |i: usize| {
        p.tuple(args)
            .and_then(|t| t.get(i).copied())
            .ok_or_else(|| Bad::Corrupt(format!("`{module}.{name}` has too few arguments")))
    };
    match (module, name) {
        ("torch._utils", "_rebuild_tensor_v2") => Ok(Some(args)),
        ("torch._utils", "_rebuild_parameter" | "_rebuild_parameter_with_state") => {
            match tensor(p, arg(0)?, depth + 1)? {
                Some(inner) => Ok(Some(inner)),
                None => Err(Bad::Corrupt(format!("`{name}` does not wrap a tensor"))),
            }
        }
        ("torch._tensor", "_rebuild_from_type_v2") => {
            // _rebuild_from_type_v2(func, new_type, args, state) = func(*args) as new_type
            match call(p, arg(0)?, arg(2)?, depth + 1)? {
                Some(inner) => Ok(Some(inner)),
                None => Err(Bad::Corrupt("`_rebuild_from_type_v2` does not rebuild a tensor".into())),
            }
        }
        (m, n) if m.starts_with("torch") && n.starts_with("_rebuild") => {
            Err(Bad::Unsupported(format!("tensors rebuilt by `{m}.{n}` (quantized, sparse, meta, ...) are not read")))
        }
        _ => Ok(None),
    }
}

/// Candle dtype and element size of a torch storage class.
fn storage_dtype(class: &str) -> (StoredDtype, Option<usize>) {
    let candle = |dtype: DType| (StoredDtype::Candle(dtype), Some(dtype.size_in_bytes()));
    let other = |size| (StoredDtype::Unsupported(class.to_string()), Some(size));
    match class {
        "DoubleStorage" => candle(DType::F64),
        "FloatStorage" => candle(DType::F32),
        "HalfStorage" => candle(DType::F16),
        "BFloat16Storage" => candle(DType::BF16),
        "LongStorage" => candle(DType::I64),
        "IntStorage" => candle(DType::I32),
        "ShortStorage" => candle(DType::I16),
        "ByteStorage" => candle(DType::U8),
        // torch bools are single bytes holding 0 or 1
        "BoolStorage" => candle(DType::U8),
        "Float8_e4m3fnStorage" => candle(DType::F8E4M3),
        "CharStorage"
        | "Float8_e5m2Storage"
        | "Float8_e4m3fnuzStorage"
        | "Float8_e5m2fnuzStorage"
        | "QInt8Storage"
        | "QUInt8Storage" => other(1),
        "ComplexHalfStorage" | "QInt32Storage" => other(4),
        "ComplexFloatStorage" => other(8),
        "ComplexDoubleStorage" => other(16),
        _ => (StoredDtype::Unsupported(class.to_string()), None),
    }
}

/// Parses the `_rebuild_tensor_v2(storage, offset, size, stride, ...)` arguments of `key` and
/// checks the view against its storage record.
fn view(p: &Pickle, args: Id, key: &str, prefix: &str, archive: &Archive<'_>) -> Result<Entry, Bad> {
    let bad = |what: &str| Bad::Corrupt(format!("malformed _rebuild_tensor_v2 arguments: {what}"));
    let args = p.tuple(args).ok_or_else(|| bad("not a tuple"))?;
    let [pid, offset, size, stride, ..] = args else {
        return Err(bad("fewer than 4"));
    };
    let Obj::PersId(pid) = p.get(*pid) else {
        return Err(bad("storage is not a persistent reference"));
    };
    let Some(&[tag, class, storage_key, _location, numel]) = p.tuple(*pid) else {
        return Err(bad("storage reference is not a 5-tuple"));
    };
    if p.str(tag) != Some("storage") {
        return Err(bad("storage reference does not start with 'storage'"));
    }
    let (module, class) = p.global(class).ok_or_else(|| bad("storage type is not a class"))?;
    if !module.starts_with("torch") {
        return Err(bad("storage type is not a torch class"));
    }
    let storage_key = p.str(storage_key).ok_or_else(|| bad("storage key is not a string"))?;
    let numel = non_negative(p.int(numel)).ok_or_else(|| bad("storage size is not an int"))?;
    let offset = non_negative(p.int(*offset)).ok_or_else(|| bad("offset is not an int"))?;
    let ints = |id: Id| -> Option<Vec<usize>> { p.tuple(id)?.iter().map(|&i| non_negative(p.int(i))).collect() };
    let shape = ints(*size).ok_or_else(|| bad("size is not a tuple of ints"))?;
    let stride = ints(*stride).ok_or_else(|| bad("stride is not a tuple of ints"))?;
    if shape.len() != stride.len() {
        return Err(bad("size and stride differ in length"));
    }

    let record_name = format!("{prefix}data/{storage_key}");
    let record = archive
        .records
        .get(&record_name)
        .ok_or_else(|| Bad::Corrupt(format!("references storage record `{record_name}`, which is missing")))?;
    let (dtype, elem_size) = storage_dtype(class);
    let elems = if shape.contains(&0) {
        0
    } else {
        shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).ok_or_else(|| bad("element count overflows"))?
    };
    // the highest element index the view touches (none when it is empty)
    let last = if elems == 0 {
        None
    } else {
        shape
            .iter()
            .zip(&stride)
            .try_fold(offset, |acc, (&d, &s)| acc.checked_add((d - 1).checked_mul(s)?))
            .map(Some)
            .ok_or_else(|| bad("view extent overflows"))?
    };
    if last.is_some_and(|last| last >= numel) {
        return Err(Bad::Corrupt(format!(
            "view (offset {offset}, shape {shape:?}, stride {stride:?}) exceeds its storage of {numel} elements"
        )));
    }
    let start = match elem_size {
        Some(size) => {
            let need = numel.checked_mul(size).ok_or_else(|| bad("storage size overflows"))?;
            if record.len < need {
                return Err(Bad::Corrupt(format!(
                    "storage record `{record_name}` holds {} bytes, its {numel} {class} elements need {need}",
                    record.len
                )));
            }
            // compressed records are an error as soon as they are used
            archive.stored(&record_name).map_err(Bad::Stored)?;
            match last {
                Some(_) => record.start + offset * size,
                None => record.start,
            }
        }
        None => record.start,
    };
    Ok(Entry {
        file_key: key.to_string(),
        info: TensorInfo { dtype, shape },
        loc: Location::View { storage: storage_key.to_string(), start, stride },
    })
}

fn non_negative(v: Option<i64>) -> Option<usize> {
    v.and_then(|v| usize::try_from(v).ok())
}
