//! Dataset statistics files (JSON) the checkpoints ship next to the weights, and the per-dimension
//! min/max ranges read from them.
//!
//! Accepted layouts of one range named `N` (e.g. `proprio`, `actions`):
//! - flat keys `N_min` / `N_max` — Cosmos Policy's `libero_dataset_statistics.json` (spec §6:
//!   `proprio_min`, `proprio_max`, `actions_min`, `actions_max`);
//! - a nested object `N: {"min": [...], "max": [...]}` — the spec does not name the keys of
//!   Fast-WAM's `libero_uncond_2cam224_dataset_stats.json`, so both layouts are read and the
//!   error names the keys that were looked for.

use std::path::Path;

use serde_json::Value;

use crate::error::{PolicyError, Result};

/// A parsed statistics file.
#[derive(Clone, Debug)]
pub struct DatasetStats {
    source: String,
    json: Value,
}

/// Per-dimension `min` and `max` of one quantity.
#[derive(Clone, Debug, PartialEq)]
pub struct Range {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

impl Range {
    pub fn dims(&self) -> usize {
        self.min.len()
    }

    /// `max − min` per dimension.
    pub fn span(&self) -> Vec<f64> {
        self.min.iter().zip(&self.max).map(|(a, b)| b - a).collect()
    }
}

impl DatasetStats {
    /// Reads and parses `path`.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let source = path.display().to_string();
        let text =
            std::fs::read_to_string(path).map_err(|e| PolicyError::stats(&source, format!("cannot read: {e}")))?;
        Self::from_json_str(source, &text)
    }

    /// Parses `text`; `source` names it in errors.
    pub fn from_json_str(source: impl Into<String>, text: &str) -> Result<Self> {
        let source = source.into();
        let json: Value =
            serde_json::from_str(text).map_err(|e| PolicyError::stats(&source, format!("not valid JSON: {e}")))?;
        if !json.is_object() {
            return Err(PolicyError::stats(&source, "the top level is not a JSON object"));
        }
        Ok(Self { source, json })
    }

    /// From an already parsed value.
    pub fn from_value(source: impl Into<String>, json: Value) -> Self {
        Self { source: source.into(), json }
    }

    pub fn source(&self) -> &str {
        &self.source
    }

    /// The range of the first of `names` present in the file, which must have `dims`
    /// dimensions with finite `min ≤ max`.
    pub fn range(&self, names: &[&str], dims: usize) -> Result<Range> {
        let err = |reason: String| PolicyError::stats(&self.source, reason);
        for name in names {
            let flat = (self.json.get(format!("{name}_min")), self.json.get(format!("{name}_max")));
            let nested = self.json.get(*name).map(|o| (o.get("min"), o.get("max")));
            let (min, max, label) = match (flat, nested) {
                ((Some(a), Some(b)), _) => (a, b, format!("`{name}_min` / `{name}_max`")),
                (_, Some((Some(a), Some(b)))) => (a, b, format!("`{name}.min` / `{name}.max`")),
                ((Some(_), None), _) => return Err(err(format!("has `{name}_min` but no `{name}_max`"))),
                ((None, Some(_)), _) => return Err(err(format!("has `{name}_max` but no `{name}_min`"))),
                (_, Some(_)) => return Err(err(format!("`{name}` needs both `min` and `max` arrays"))),
                _ => continue,
            };
            let read = |v: &Value, which: &str| -> Result<Vec<f64>> {
                let arr = v.as_array().ok_or_else(|| err(format!("{name} {which} is not an array")))?;
                arr.iter()
                    .enumerate()
                    .map(|(i, x)| {
                        x.as_f64()
                            .filter(|f| f.is_finite())
                            .ok_or_else(|| err(format!("{name} {which}[{i}] = {x} is not a finite number")))
                    })
                    .collect()
            };
            let range = Range { min: read(min, "min")?, max: read(max, "max")? };
            if range.min.len() != dims || range.max.len() != dims {
                return Err(err(format!(
                    "{label} have {} / {} entries; the model's {name} has {dims} dimensions",
                    range.min.len(),
                    range.max.len()
                )));
            }
            if let Some(i) = range.min.iter().zip(&range.max).position(|(a, b)| b < a) {
                return Err(err(format!("{name} dimension {i}: max {} < min {}", range.max[i], range.min[i])));
            }
            return Ok(range);
        }
        let looked: Vec<String> = names.iter().map(|n| format!("`{n}_min`/`{n}_max` or `{n}: {{min, max}}`")).collect();
        Err(err(format!("missing field: no {}", looked.join(", nor "))))
    }
}

/// Checks a raw state vector: length `dims`, every entry finite.
pub fn check_state(state: &[f64], dims: usize) -> Result<()> {
    if state.len() != dims {
        return Err(PolicyError::state(format!("{} values, the model expects {dims}", state.len())));
    }
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(PolicyError::state(format!("entry {i} is {} (not finite)", state[i])));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_and_nested_layouts() {
        let s = DatasetStats::from_json_str(
            "t",
            r#"{"proprio_min": [0, -1], "proprio_max": [2, 1], "action": {"min": [1], "max": [3]}}"#,
        )
        .unwrap();
        let p = s.range(&["proprio"], 2).unwrap();
        assert_eq!((p.min.clone(), p.max.clone(), p.span()), (vec![0.0, -1.0], vec![2.0, 1.0], vec![2.0, 2.0]));
        assert_eq!(s.range(&["actions", "action"], 1).unwrap().min, vec![1.0]);
    }

    #[test]
    fn errors_name_the_field() {
        let s =
            DatasetStats::from_json_str("stats.json", r#"{"proprio_min": [0, "x"], "proprio_max": [1, 1]}"#).unwrap();
        let e = s.range(&["proprio"], 2).unwrap_err().to_string();
        assert!(e.contains("stats.json") && e.contains("proprio min[1]"), "{e}");
        let e = s.range(&["actions"], 7).unwrap_err().to_string();
        assert!(e.contains("missing field") && e.contains("actions_min"), "{e}");
        let s = DatasetStats::from_json_str("s", r#"{"proprio_min": [0, 0]}"#).unwrap();
        assert!(s.range(&["proprio"], 2).unwrap_err().to_string().contains("no `proprio_max`"));
        let s = DatasetStats::from_json_str("s", r#"{"proprio_min": [0], "proprio_max": [1]}"#).unwrap();
        assert!(s.range(&["proprio"], 9).unwrap_err().to_string().contains("9 dimensions"));
        let s = DatasetStats::from_json_str("s", r#"{"proprio_min": [2], "proprio_max": [1]}"#).unwrap();
        assert!(s.range(&["proprio"], 1).unwrap_err().to_string().contains("max 1 < min 2"));
        assert!(DatasetStats::from_json_str("s", "[1]").is_err());
        assert!(DatasetStats::from_file("/nonexistent/stats.json").unwrap_err().to_string().contains("cannot read"));
    }

    #[test]
    fn state_checks() {
        assert!(check_state(&[0.0, 1.0], 2).is_ok());
        assert!(check_state(&[0.0], 2).unwrap_err().to_string().contains("1 values"));
        let e = check_state(&[0.0, f64::NAN], 2).unwrap_err().to_string();
        assert!(e.contains("entry 1 is NaN"), "{e}");
    }
}
