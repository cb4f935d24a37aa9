//! Comparison of computed tensors with the golden vectors of the official code.
//!
//! Error of a tensor = L2-relative `‖a − b‖₂ / ‖b‖₂` (b = golden) plus max-abs, in f64.
//! Tolerances (CONVENTIONS.md): 1e-5 for tensors of a single call, 1e-4 for multi-step
//! trajectories; `--tol X` sets the single-call tolerance and scales the other by the same factor.

use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

/// A problem opening or reading a golden folder.
#[derive(Debug, thiserror::Error)]
pub enum GoldenError {
    #[error("golden file {path}: {source}")]
    Read { path: PathBuf, source: candle_core::Error },
    #[error("golden config {path}: {reason}")]
    Config { path: PathBuf, reason: String },
    #[error("golden folder {dir} has no tensor `{name}`")]
    NoTensor { dir: PathBuf, name: String },
}

/// Why a model's verification could not run (a failing tensor is a report row, not an error).
#[derive(Debug, thiserror::Error)]
pub enum VerifyError {
    #[error(transparent)]
    Golden(#[from] GoldenError),
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    #[error("config.json: {0}")]
    Config(String),
    #[error("model: {0}")]
    Model(#[from] candle_core::Error),
}

/// A golden folder: its recorded tensors and its `config.json`.
pub struct Golden {
    dir: PathBuf,
    tensors: HashMap<String, Tensor>,
    config: serde_json::Value,
}

impl Golden {
    /// Opens `dir/io.safetensors` and `dir/config.json`.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, GoldenError> {
        Self::open_with(dir, "io.safetensors")
    }

    /// Opens `dir/<io_file>` (e.g. umT5's `wan_io.safetensors`) and `dir/config.json`.
    pub fn open_with(dir: impl AsRef<Path>, io_file: &str) -> Result<Self, GoldenError> {
        let dir = dir.as_ref().to_path_buf();
        let io = dir.join(io_file);
        let tensors = candle_core::safetensors::load(&io, &Device::Cpu)
            .map_err(|source| GoldenError::Read { path: io, source })?;
        let cfg_path = dir.join("config.json");
        let text = std::fs::read_to_string(&cfg_path)
            .map_err(|e| GoldenError::Config { path: cfg_path.clone(), reason: e.to_string() })?;
        let config =
            serde_json::from_str(&text).map_err(|e| GoldenError::Config { path: cfg_path, reason: e.to_string() })?;
        Ok(Self { dir, tensors, config })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The parsed `config.json`.
    pub fn config(&self) -> &serde_json::Value {
        &self.config
    }

    /// A recorded tensor by name.
    pub fn tensor(&self, name: &str) -> Result<&Tensor, GoldenError> {
        self.tensors.get(name).ok_or_else(|| GoldenError::NoTensor { dir: self.dir.clone(), name: name.to_string() })
    }

    /// All tensor names, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut names: Vec<&str> = self.tensors.keys().map(String::as_str).collect();
        names.sort_unstable();
        names
    }
}

/// Which tolerance applies to a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// One forward, one block, one denoiser call, one encoder/decoder stage.
    SingleCall,
    /// Sampler states after several steps, full inferences, many-stage outputs.
    Trajectory,
}

/// The tolerance pair; `trajectory = 10 × single`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerances {
    pub single: f64,
}

impl Default for Tolerances {
    fn default() -> Self {
        Self { single: 1e-5 }
    }
}

impl Tolerances {
    pub fn for_kind(&self, kind: Kind) -> f64 {
        match kind {
            Kind::SingleCall => self.single,
            Kind::Trajectory => self.single * 10.0,
        }
    }
}

/// Max-abs and L2-relative error of `actual` against `expected`, in f64.
pub fn compare(actual: &Tensor, expected: &Tensor) -> candle_core::Result<(f64, f64)> {
    if actual.dims() != expected.dims() {
        candle_core::bail!("shape {:?}, golden has {:?}", actual.dims(), expected.dims());
    }
    let a = actual.to_device(&Device::Cpu)?.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let b = expected.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let (mut max_abs, mut diff2, mut ref2) = (0f64, 0f64, 0f64);
    for (x, y) in a.iter().zip(&b) {
        let d = x - y;
        max_abs = max_abs.max(d.abs());
        diff2 += d * d;
        ref2 += y * y;
    }
    if a.iter().any(|x| !x.is_finite()) {
        return Ok((f64::INFINITY, f64::INFINITY));
    }
    let rel = if ref2 > 0.0 { (diff2 / ref2).sqrt() } else { diff2.sqrt() };
    Ok((max_abs, rel))
}

/// Outcome of one golden tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum Status {
    Passed,
    Failed,
    NotSupported,
    /// A recorded input the verifier fed to the model (nothing to compare).
    Input,
}

/// One row of a verification report.
#[derive(Clone, Debug)]
pub struct Row {
    pub status: Status,
    pub max_abs: Option<f64>,
    pub rel_l2: Option<f64>,
    pub tol: Option<f64>,
    pub note: Option<String>,
}

/// Every golden tensor of a folder with its outcome; rows nobody checked stay not-supported.
pub struct Report {
    rows: BTreeMap<String, Row>,
    tolerances: Tolerances,
}

impl Report {
    /// A report with one not-yet-supported row per tensor of `golden`.
    pub fn new(golden: &Golden, tolerances: Tolerances) -> Self {
        let rows = golden
            .names()
            .into_iter()
            .map(|n| {
                (
                    n.to_string(),
                    Row { status: Status::NotSupported, max_abs: None, rel_l2: None, tol: None, note: None },
                )
            })
            .collect();
        Self { rows, tolerances }
    }

    pub fn tolerances(&self) -> Tolerances {
        self.tolerances
    }

    /// Compares `actual` with the golden tensor `name` and records pass/fail.
    pub fn check(&mut self, golden: &Golden, name: &str, actual: &Tensor, kind: Kind) -> Result<(), GoldenError> {
        self.check_as(golden, name, name, actual, kind)
    }

    /// Compares `actual` with the golden tensor `expected` and records it as row `name`: a
    /// second way of computing a recorded tensor (e.g. `fm.z.resumed` against `fm.z`).
    pub fn check_as(
        &mut self,
        golden: &Golden,
        name: &str,
        expected: &str,
        actual: &Tensor,
        kind: Kind,
    ) -> Result<(), GoldenError> {
        let expected = golden.tensor(expected)?;
        let tol = self.tolerances.for_kind(kind);
        let row = match compare(actual, expected) {
            Ok((max_abs, rel)) => Row {
                status: if rel <= tol { Status::Passed } else { Status::Failed },
                max_abs: Some(max_abs),
                rel_l2: Some(rel),
                tol: Some(tol),
                note: None,
            },
            Err(e) => {
                Row { status: Status::Failed, max_abs: None, rel_l2: None, tol: Some(tol), note: Some(e.to_string()) }
            }
        };
        self.rows.insert(name.to_string(), row);
        Ok(())
    }

    /// Marks `name` as an input the verifier fed to the model.
    pub fn input(&mut self, golden: &Golden, name: &str) -> Result<(), GoldenError> {
        golden.tensor(name)?;
        self.rows.insert(
            name.to_string(),
            Row { status: Status::Input, max_abs: None, rel_l2: None, tol: None, note: None },
        );
        Ok(())
    }

    /// Records a failure that has no numeric error (e.g. the computation itself errored).
    pub fn fail(&mut self, name: &str, note: impl Into<String>) {
        self.rows.insert(
            name.to_string(),
            Row { status: Status::Failed, max_abs: None, rel_l2: None, tol: None, note: Some(note.into()) },
        );
    }

    /// Rows in name order.
    pub fn rows(&self) -> impl Iterator<Item = (&str, &Row)> {
        self.rows.iter().map(|(n, r)| (n.as_str(), r))
    }

    pub fn count(&self, status: Status) -> usize {
        self.rows.values().filter(|r| r.status == status).count()
    }

    /// Largest L2-relative error among the checked rows.
    pub fn worst(&self) -> Option<(&str, f64)> {
        self.rows.iter().filter_map(|(n, r)| r.rel_l2.map(|e| (n.as_str(), e))).fold(
            None,
            |acc: Option<(&str, f64)>, (n, e)| match acc {
                Some((_, w)) if w >= e => acc,
                _ => Some((n, e)),
            },
        )
    }

    /// The checked row with the largest L2-relative error among the rows whose name `pick`
    /// accepts, as (name, rel_l2, max_abs).
    pub fn worst_where(&self, pick: impl Fn(&str) -> bool) -> Option<(&str, f64, f64)> {
        self.rows
            .iter()
            .filter(|(n, _)| pick(n))
            .filter_map(|(n, r)| r.rel_l2.map(|e| (n.as_str(), e, r.max_abs.unwrap_or(0.0))))
            .fold(None, |acc, row| match acc {
                Some(w) if w.1 >= row.1 => Some(w),
                _ => Some(row),
            })
    }

    /// The worst checked row of every group, a group being a row name up to its first numeric
    /// segment (`video.h.3` → `video.h`), as group → (name, rel_l2).
    pub fn worst_by_group(&self) -> BTreeMap<String, (&str, f64)> {
        let mut worst: BTreeMap<String, (&str, f64)> = BTreeMap::new();
        for (name, row) in &self.rows {
            let Some(e) = row.rel_l2 else { continue };
            let group = name.split('.').take_while(|p| p.parse::<usize>().is_err()).collect::<Vec<_>>().join(".");
            let slot = worst.entry(group).or_insert((name.as_str(), e));
            if e > slot.1 {
                *slot = (name.as_str(), e);
            }
        }
        worst
    }

    /// Exit status of `verify`: nothing failed, and with `strict` nothing unsupported.
    pub fn success(&self, strict: bool) -> bool {
        self.count(Status::Failed) == 0 && (!strict || self.count(Status::NotSupported) == 0)
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let width = self.rows.keys().map(|n| n.len()).max().unwrap_or(4).max(6);
        writeln!(f, "{:<width$}  {:>11}  {:>11}  {:>8}  status", "tensor", "max_abs", "rel_l2", "tol")?;
        let num = |v: Option<f64>| v.map(|x| format!("{x:.3e}")).unwrap_or_else(|| "-".into());
        for (name, r) in &self.rows {
            let status = match r.status {
                Status::Passed => "passed",
                Status::Failed => "FAILED",
                Status::NotSupported => "not yet supported",
                Status::Input => "input",
            };
            write!(f, "{name:<width$}  {:>11}  {:>11}  {:>8}  {status}", num(r.max_abs), num(r.rel_l2), num(r.tol))?;
            if let Some(note) = &r.note {
                write!(f, " ({note})")?;
            }
            writeln!(f)?;
        }
        write!(
            f,
            "{} passed, {} failed, {} not yet supported, {} inputs",
            self.count(Status::Passed),
            self.count(Status::Failed),
            self.count(Status::NotSupported),
            self.count(Status::Input)
        )?;
        if let Some((name, e)) = self.worst() {
            write!(f, "; worst rel_l2 {e:.3e} ({name})")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_error_and_tolerances() {
        let d = &Device::Cpu;
        let b = Tensor::new(&[3f32, 4.], d).unwrap();
        let a = Tensor::new(&[3f32, 4.5], d).unwrap();
        let (max_abs, rel) = compare(&a, &b).unwrap();
        assert_eq!(max_abs, 0.5);
        assert!((rel - 0.1).abs() < 1e-12);
        assert!(compare(&a.reshape((1, 2)).unwrap(), &b).is_err());
        let nan = Tensor::new(&[f32::NAN, 4.], d).unwrap();
        assert_eq!(compare(&nan, &b).unwrap().1, f64::INFINITY);
        let t = Tolerances { single: 2e-5 };
        assert_eq!(t.for_kind(Kind::Trajectory), 2e-4);
    }

    #[test]
    fn check_as_records_a_row_of_its_own() {
        let d = &Device::Cpu;
        let z = Tensor::new(&[3f32, 4.], d).unwrap();
        let tensors = HashMap::from([("z".to_string(), z.clone())]);
        let golden = Golden { dir: PathBuf::from("g"), tensors, config: serde_json::Value::Null };
        let mut report = Report::new(&golden, Tolerances::default());
        let off = Tensor::new(&[3f32, 4.5], d).unwrap();
        report.check_as(&golden, "z.other", "z", &off, Kind::Trajectory).unwrap();
        let rows: Vec<_> = report.rows().map(|(n, r)| (n, r.status.clone(), r.rel_l2)).collect();
        assert_eq!(rows, [("z", Status::NotSupported, None), ("z.other", Status::Failed, Some(0.1))]);
        report.check_as(&golden, "z.again", "z", &z, Kind::SingleCall).unwrap();
        assert_eq!(report.count(Status::Passed), 1);
        assert!(report.check_as(&golden, "y.other", "y", &z, Kind::SingleCall).is_err());
    }

    #[test]
    fn worst_rows_by_pattern_and_by_group() {
        let row = |rel: Option<f64>| Row { status: Status::Passed, max_abs: rel, rel_l2: rel, tol: None, note: None };
        let rows = [("video.h.0", Some(1e-7)), ("video.h.1", Some(3e-7)), ("video.x", Some(2e-7)), ("in.noise", None)]
            .into_iter()
            .map(|(n, e)| (n.to_string(), row(e)))
            .collect();
        let report = Report { rows, tolerances: Tolerances::default() };
        assert_eq!(report.worst_where(|n| n.starts_with("video.")), Some(("video.h.1", 3e-7, 3e-7)));
        assert_eq!(report.worst_where(|n| n.starts_with("in.")), None);
        let groups: Vec<_> = report.worst_by_group().into_iter().collect();
        assert_eq!(groups, [("video.h".to_string(), ("video.h.1", 3e-7)), ("video.x".to_string(), ("video.x", 2e-7))]);
    }
}
