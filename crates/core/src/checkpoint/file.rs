//! [`Checkpoint`]: an indexed, memory-mapped checkpoint file whose tensors are read on demand.

use std::collections::BTreeMap;
use std::fs::File;
use std::ops::Deref;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::error::CheckpointError;
use super::keymap::KeyMap;
use super::{safetensors, torch};

/// The container format of a checkpoint file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// A safetensors file.
    Safetensors,
    /// A `torch.save` zip archive (`.pt`, `.pth`, `.bin`), PyTorch ≥ 1.6.
    TorchZip,
}

/// Element type of a stored tensor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StoredDtype {
    /// Readable as this candle dtype (bools are read as `U8` 0/1).
    Candle(DType),
    /// Not representable in candle; the file's own name of the type.
    Unsupported(String),
}

/// Dtype and shape of a stored tensor.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    /// Element type as stored.
    pub dtype: StoredDtype,
    /// Shape (empty for a 0-dim scalar).
    pub shape: Vec<usize>,
}

/// An entry of the file that is not served as a tensor, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Skipped {
    /// The key in the file (dotted for nested dicts).
    pub key: String,
    /// Which rule dropped it ("not a tensor (int 12345)", "training counter (`accum_*`)", ...).
    pub reason: String,
}

/// A file entry that an alias rule folded into another key.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Alias {
    /// The alias's key in the file.
    pub alias: String,
    /// The key it is served under.
    pub canonical: String,
}

/// Where a tensor's bytes live in the file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum Location {
    /// A contiguous byte range (safetensors).
    Bytes { start: usize, end: usize },
    /// A strided view of a torch storage record: `start` is the byte of element 0.
    View { storage: String, start: usize, stride: Vec<usize> },
}

/// One tensor of the index.
#[derive(Clone, Debug)]
pub(crate) struct Entry {
    /// The key in the file (before key mapping).
    pub file_key: String,
    pub info: TensorInfo,
    pub loc: Location,
}

/// What a format reader produces: the tensors (keyed by file key) and the skipped values.
pub(crate) struct RawIndex {
    pub entries: Vec<Entry>,
    pub skipped: Vec<Skipped>,
}

/// The file's bytes: memory-mapped, or owned for [`Checkpoint::from_bytes`].
enum Data {
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl Deref for Data {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            Data::Mapped(map) => map,
            Data::Owned(bytes) => bytes,
        }
    }
}

/// An opened checkpoint: the index of its tensors under (mapped) keys, with the file's bytes
/// kept memory-mapped. Tensor bytes are only touched by [`Checkpoint::get`] /
/// [`Checkpoint::raw_bytes`], so opening a 16 GB file costs the header and the pickle.
pub struct Checkpoint {
    file: String,
    format: Format,
    data: Data,
    pub(crate) tensors: BTreeMap<String, Entry>,
    pub(crate) skipped: Vec<Skipped>,
    pub(crate) aliases: Vec<Alias>,
}

impl std::fmt::Debug for Checkpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Checkpoint")
            .field("file", &self.file)
            .field("format", &self.format)
            .field("tensors", &self.tensors.len())
            .field("skipped", &self.skipped.len())
            .field("aliases", &self.aliases.len())
            .finish()
    }
}

impl Checkpoint {
    /// Opens and indexes a safetensors file or `torch.save` zip archive (keys as in the file;
    /// nested dicts flattened to dotted keys). Apply a [`KeyMap`] with [`Checkpoint::map`].
    pub fn open(path: impl AsRef<Path>) -> Result<Self, CheckpointError> {
        let path = path.as_ref();
        let io = |source| CheckpointError::Io { path: path.to_path_buf(), source };
        let file = File::open(path).map_err(io)?;
        let meta = file.metadata().map_err(io)?;
        let name = path.display().to_string();
        if meta.is_dir() {
            return Err(CheckpointError::NotACheckpoint { file: name, looks_like: "a directory".into() });
        }
        let data = if meta.len() == 0 {
            Data::Owned(Vec::new())
        } else {
            // SAFETY: the map is read-only. As with every memory-mapped loader (candle's
            // `MmapedSafetensors` included), the file must not be truncated or rewritten while
            // the checkpoint is alive.
            Data::Mapped(unsafe { memmap2::Mmap::map(&file) }.map_err(io)?)
        };
        Self::index(name, data)
    }

    /// Indexes a checkpoint held in memory; `name` stands for the file in messages.
    pub fn from_bytes(name: impl Into<String>, bytes: Vec<u8>) -> Result<Self, CheckpointError> {
        Self::index(name.into(), Data::Owned(bytes))
    }

    /// Applies a key mapping: selects, renames, skips and collapses aliases (see [`KeyMap`]).
    pub fn map(self, keymap: &KeyMap) -> Result<Self, CheckpointError> {
        keymap.apply(self)
    }

    fn index(file: String, data: Data) -> Result<Self, CheckpointError> {
        let format = detect(&file, &data)?;
        let raw = match format {
            Format::Safetensors => safetensors::index(&file, &data)?,
            Format::TorchZip => torch::index(&file, &data)?,
        };
        let mut tensors = BTreeMap::new();
        for entry in raw.entries {
            if let Some(first) = tensors.insert(entry.file_key.clone(), entry) {
                return Err(CheckpointError::Corrupt {
                    file,
                    what: format!(
                        "two entries flatten to the key `{}` (a nested dict and a dotted key?)",
                        first.file_key
                    ),
                });
            }
        }
        Ok(Self { file, format, data, tensors, skipped: raw.skipped, aliases: Vec::new() })
    }

    /// The file this checkpoint was opened from.
    pub fn file(&self) -> &str {
        &self.file
    }

    /// The container format.
    pub fn format(&self) -> Format {
        self.format
    }

    /// Number of tensors served.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether no tensor is served.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// The served keys, sorted.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// Dtype and shape of `key`, without reading it.
    pub fn info(&self, key: &str) -> Option<&TensorInfo> {
        self.tensors.get(key).map(|e| &e.info)
    }

    /// Accounts for the keys `in_scope` accepts without reading them: `Ok` if they are exactly
    /// `expected` (key → shape), else one [`CheckpointError::Mismatch`] listing every missing
    /// (sorted), mis-shaped and unexpected (sorted) key, as the strict builder reports the keys
    /// it serves.
    pub fn check_keys(
        &self,
        expected: &BTreeMap<String, Vec<usize>>,
        in_scope: impl Fn(&str) -> bool,
    ) -> Result<(), CheckpointError> {
        let file = self.file().to_string();
        let mut problems = Vec::new();
        let missing: Vec<String> = expected.keys().filter(|k| self.info(k).is_none()).cloned().collect();
        if !missing.is_empty() {
            problems.push(CheckpointError::MissingKeys { file: file.clone(), keys: missing });
        }
        for (key, shape) in expected {
            if let Some(info) = self.info(key).filter(|info| &info.shape != shape) {
                problems.push(CheckpointError::ShapeMismatch {
                    file: file.clone(),
                    key: key.clone(),
                    expected: shape.clone(),
                    found: info.shape.clone(),
                });
            }
        }
        let unexpected: Vec<String> =
            self.keys().filter(|k| in_scope(k) && !expected.contains_key(*k)).map(str::to_string).collect();
        if !unexpected.is_empty() {
            problems.push(CheckpointError::UnexpectedKeys { file: file.clone(), keys: unexpected });
        }
        CheckpointError::all_of(file, problems)
    }

    /// File entries that are not served, with the rule that dropped each.
    pub fn skipped(&self) -> &[Skipped] {
        &self.skipped
    }

    /// File entries folded into another key by an alias rule.
    pub fn aliases(&self) -> &[Alias] {
        &self.aliases
    }

    /// The raw little-endian bytes of `key` (C-contiguous, `shape` product × element size).
    pub fn raw_bytes(&self, key: &str) -> Result<&[u8], CheckpointError> {
        let entry = self.entry(key)?;
        self.bytes_of(key, entry)
    }

    /// Reads `key` onto `device` in its stored dtype.
    pub fn get(&self, key: &str, device: &Device) -> Result<Tensor, CheckpointError> {
        let entry = self.entry(key)?;
        let dtype = self.dtype_of(key, entry)?;
        let bytes = self.bytes_of(key, entry)?;
        Tensor::from_raw_buffer(bytes, dtype, &entry.info.shape, device).map_err(|source| CheckpointError::Tensor {
            file: self.file.clone(),
            key: key.to_string(),
            source: Box::new(source),
        })
    }

    fn entry(&self, key: &str) -> Result<&Entry, CheckpointError> {
        self.tensors
            .get(key)
            .ok_or_else(|| CheckpointError::MissingKeys { file: self.file.clone(), keys: vec![key.to_string()] })
    }

    fn dtype_of(&self, key: &str, entry: &Entry) -> Result<DType, CheckpointError> {
        match &entry.info.dtype {
            StoredDtype::Candle(dtype) => Ok(*dtype),
            StoredDtype::Unsupported(name) => Err(CheckpointError::UnsupportedDtype {
                file: self.file.clone(),
                key: key.to_string(),
                dtype: name.clone(),
            }),
        }
    }

    pub(crate) fn bytes_of(&self, key: &str, entry: &Entry) -> Result<&[u8], CheckpointError> {
        match &entry.loc {
            Location::Bytes { start, end } => Ok(&self.data[*start..*end]),
            Location::View { start, stride, .. } => {
                let shape = &entry.info.shape;
                if !is_contiguous(shape, stride) {
                    return Err(CheckpointError::NonContiguous {
                        file: self.file.clone(),
                        key: key.to_string(),
                        shape: shape.clone(),
                        stride: stride.clone(),
                    });
                }
                let size = self.dtype_of(key, entry)?.size_in_bytes();
                // the reader checked that the view lies inside its storage record
                let len = shape.iter().product::<usize>() * size;
                Ok(&self.data[*start..*start + len])
            }
        }
    }
}

/// Whether `stride` is the row-major stride of `shape` (size-1 dims may have any stride).
fn is_contiguous(shape: &[usize], stride: &[usize]) -> bool {
    if shape.contains(&0) {
        return true;
    }
    let mut expected = 1;
    for (&d, &s) in shape.iter().zip(stride).rev() {
        if d != 1 && s != expected {
            return false;
        }
        expected *= d;
    }
    true
}

/// Tells the format from the first bytes, or says what the file looks like instead.
fn detect(file: &str, data: &[u8]) -> Result<Format, CheckpointError> {
    if data.starts_with(b"PK\x03\x04") || data.starts_with(b"PK\x05\x06") {
        return Ok(Format::TorchZip);
    }
    if data.len() > 8 && data[8] == b'{' {
        return Ok(Format::Safetensors);
    }
    Err(CheckpointError::NotACheckpoint { file: file.to_string(), looks_like: looks_like(data) })
}

fn looks_like(data: &[u8]) -> String {
    const LEGACY_TORCH: &[u8] = b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19";
    let known: &[(&[u8], &str)] = &[
        (LEGACY_TORCH, "the legacy torch.save format of PyTorch < 1.6; re-save it with a newer PyTorch"),
        (b"version https://git-lfs", "a Git LFS pointer, not the file itself (run `git lfs pull`)"),
        (b"\x89HDF\r\n\x1a\n", "an HDF5 file"),
        (b"GGUF", "a GGUF file"),
        (b"\x93NUMPY", "a NumPy .npy array"),
        (b"\x1f\x8b", "gzip-compressed data"),
        (b"\x7fELF", "an executable"),
        (b"<", "an HTML/XML text file (a download error page?)"),
        (b"{", "a JSON text file"),
    ];
    if data.is_empty() {
        return "an empty file".into();
    }
    if let Some((_, what)) = known.iter().find(|(magic, _)| data.starts_with(magic)) {
        return (*what).into();
    }
    if data[0] == 0x80 && data.get(1).is_some_and(|p| (2..=5).contains(p)) {
        return "a bare pickle, not a torch.save zip archive".into();
    }
    let head = &data[..data.len().min(16)];
    let hex: Vec<String> = head.iter().map(|b| format!("{b:02x}")).collect();
    format!("{} bytes starting with {}", data.len(), hex.join(" "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contiguity() {
        assert!(is_contiguous(&[2, 3], &[3, 1]));
        assert!(is_contiguous(&[], &[]));
        assert!(is_contiguous(&[1, 4], &[1, 1]), "size-1 dims may have any stride");
        assert!(is_contiguous(&[0, 4], &[7, 9]), "empty tensors are contiguous");
        assert!(!is_contiguous(&[2, 3], &[1, 2]), "transposed");
        assert!(!is_contiguous(&[2, 3], &[6, 2]), "every other element");
    }

    #[test]
    fn describes_non_checkpoints() {
        for (bytes, needle) in [
            (&b""[..], "empty file"),
            (b"version https://git-lfs.github.com/spec/v1\noid sha256:ab", "Git LFS"),
            (b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19\x2e", "legacy torch.save"),
            (b"\x80\x04\x95.", "bare pickle"),
            (b"<!DOCTYPE html>", "HTML"),
            (b"\x01\x02\x03", "3 bytes starting with 01 02 03"),
        ] {
            let err = Checkpoint::from_bytes("x.pt", bytes.to_vec()).unwrap_err();
            assert!(
                matches!(&err, CheckpointError::NotACheckpoint { looks_like, .. } if looks_like.contains(needle)),
                "{err}"
            );
        }
    }
}
