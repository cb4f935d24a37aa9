//! candle-nn `VarBuilder` backends: [`StrictBackend`] serves a [`Checkpoint`] and reports every
//! mismatch at once, [`MetaBackend`] builds a model at any size without memory and records what
//! it asks for.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

use super::error::CheckpointError;
use super::file::{Checkpoint, StoredDtype};

/// A zero-cost stand-in of any shape: one zero broadcast (stride 0), no allocation of `shape`.
fn placeholder(shape: &Shape, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
    Tensor::zeros((), dtype, device)?.broadcast_as(shape)
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

#[derive(Debug, Default)]
struct StrictLog {
    requested: BTreeSet<String>,
    missing: BTreeSet<String>,
    problems: Vec<CheckpointError>,
}

/// Serves the tensors of a [`Checkpoint`] to a `VarBuilder`, strictly.
///
/// Each requested tensor is read, cast to the requested dtype and put on the requested device.
/// A key that is missing, mis-shaped, of an unsupported dtype or unreadable is recorded and
/// answered with a zero-cost placeholder, so model construction runs to the end; then
/// [`finish`](Self::finish) reports every problem together, including the checkpoint's keys that
/// were never requested. Clones share one log.
#[derive(Clone, Debug)]
pub struct StrictBackend<'a> {
    ckpt: &'a Checkpoint,
    log: Arc<Mutex<StrictLog>>,
}

impl<'a> StrictBackend<'a> {
    /// A backend over `ckpt` with an empty log.
    pub fn new(ckpt: &'a Checkpoint) -> Self {
        Self { ckpt, log: Arc::default() }
    }

    /// A `VarBuilder` reading through this backend (sharing its log).
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'a> {
        VarBuilder::from_backend(Box::new(self.clone()), dtype, device.clone())
    }

    /// `Ok` if every request was served and every tensor of the checkpoint was requested;
    /// otherwise [`CheckpointError::Mismatch`] listing all missing keys (sorted), per-key shape,
    /// dtype and read problems (in request order) and all unexpected keys (sorted).
    pub fn finish(self) -> Result<(), CheckpointError> {
        let mut log = lock(&self.log);
        let file = self.ckpt.file().to_string();
        let mut problems = Vec::new();
        if !log.missing.is_empty() {
            problems.push(CheckpointError::MissingKeys {
                file: file.clone(),
                keys: std::mem::take(&mut log.missing).into_iter().collect(),
            });
        }
        problems.append(&mut log.problems);
        let unexpected: Vec<String> =
            self.ckpt.keys().filter(|k| !log.requested.contains(*k)).map(str::to_string).collect();
        if !unexpected.is_empty() {
            problems.push(CheckpointError::UnexpectedKeys { file: file.clone(), keys: unexpected });
        }
        CheckpointError::all_of(file, problems)
    }

    /// Serves one request; `Err` only for failures that are not the checkpoint's fault.
    fn serve(&self, shape: &Shape, key: &str, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
        let file = self.ckpt.file().to_string();
        let mut log = lock(&self.log);
        log.requested.insert(key.to_string());
        let Some(info) = self.ckpt.info(key) else {
            log.missing.insert(key.to_string());
            return placeholder(shape, dtype, device);
        };
        let problem = if info.shape != shape.dims() {
            Some(CheckpointError::ShapeMismatch {
                file,
                key: key.to_string(),
                expected: shape.dims().to_vec(),
                found: info.shape.clone(),
            })
        } else if let StoredDtype::Unsupported(name) = &info.dtype {
            Some(CheckpointError::UnsupportedDtype { file, key: key.to_string(), dtype: name.clone() })
        } else {
            None
        };
        if let Some(problem) = problem {
            log.problems.push(problem);
            return placeholder(shape, dtype, device);
        }
        drop(log);
        match self.ckpt.get(key, device) {
            Ok(tensor) => tensor.to_dtype(dtype),
            Err(CheckpointError::Tensor { source, .. }) => Err(*source),
            Err(problem) => {
                lock(&self.log).problems.push(problem);
                placeholder(shape, dtype, device)
            }
        }
    }
}

impl SimpleBackend for StrictBackend<'_> {
    fn get(&self, shape: Shape, name: &str, _: Init, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
        self.serve(&shape, name, dtype, device)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
        let Some(info) = self.ckpt.info(name) else {
            let mut log = lock(&self.log);
            log.requested.insert(name.to_string());
            log.missing.insert(name.to_string());
            return Err(candle_core::Error::CannotFindTensor { path: name.to_string() });
        };
        let shape = Shape::from(info.shape.clone());
        self.serve(&shape, name, dtype, device)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.ckpt.info(name).is_some()
    }
}

/// Builds a model strictly from `ckpt`: `build` gets a `VarBuilder` of the given dtype and
/// device; afterwards every missing, mis-shaped, unreadable and unexpected key is reported
/// together ([`CheckpointError::Mismatch`]). A constructor error with no checkpoint problem is
/// [`CheckpointError::Build`].
pub fn build_strict<'a, M>(
    ckpt: &'a Checkpoint,
    dtype: DType,
    device: &Device,
    build: impl FnOnce(VarBuilder<'a>) -> candle_core::Result<M>,
) -> Result<M, CheckpointError> {
    let strict = StrictBackend::new(ckpt);
    let built = build(strict.var_builder(dtype, device));
    strict.finish()?;
    built.map_err(|source| CheckpointError::Build { file: ckpt.file().to_string(), source: Box::new(source) })
}

/// A tensor requested from a [`MetaBackend`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorRequest {
    /// The requested shape.
    pub shape: Vec<usize>,
    /// The requested dtype.
    pub dtype: DType,
}

impl TensorRequest {
    /// Number of elements.
    pub fn elem_count(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Builds a model of any size at no cost (every tensor is a broadcast zero) and records the key,
/// shape and dtype of every request: full-size parameter counts and key sets without weights.
///
/// `contains_tensor` answers `true` (every optional tensor is taken as present). Clones share one
/// record.
#[derive(Clone, Debug, Default)]
pub struct MetaBackend {
    requests: Arc<Mutex<BTreeMap<String, TensorRequest>>>,
}

impl MetaBackend {
    /// A backend with an empty record.
    pub fn new() -> Self {
        Self::default()
    }

    /// A `VarBuilder` recording into this backend.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), dtype, device.clone())
    }

    /// Every requested key (sorted) with the shape and dtype of its first request.
    pub fn requests(&self) -> BTreeMap<String, TensorRequest> {
        lock(&self.requests).clone()
    }

    /// Total elements over the distinct requested keys.
    pub fn param_count(&self) -> usize {
        lock(&self.requests).values().map(TensorRequest::elem_count).sum()
    }
}

impl SimpleBackend for MetaBackend {
    fn get(&self, shape: Shape, name: &str, _: Init, dtype: DType, device: &Device) -> candle_core::Result<Tensor> {
        lock(&self.requests)
            .entry(name.to_string())
            .or_insert_with(|| TensorRequest { shape: shape.dims().to_vec(), dtype });
        placeholder(&shape, dtype, device)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("MetaBackend needs a shape for `{name}`; use `get`")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}
