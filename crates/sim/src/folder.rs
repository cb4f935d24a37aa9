//! A trained model's folder: its `config.json` (the task, the model's spec and the latent
//! statistics, [`ModelFolder`]) beside `weights.safetensors`, and its training log `train.json`
//! ([`crate::training::read_log`]).

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;
use wamachine_policy::PolicyError;

/// The `config.json` of a model folder.
pub trait ModelFolder: Serialize + DeserializeOwned {
    /// Checks a file once read: its spec against its task (nothing, unless the model says).
    fn check(&self) -> Result<(), String> {
        Ok(())
    }

    /// Reads `DIR/config.json` and checks it; the errors name the file.
    fn read(dir: &Path) -> Result<Self, PolicyError> {
        let path = dir.join("config.json");
        let usage = |e: &dyn std::fmt::Display| PolicyError::Usage(format!("{}: {e}", path.display()));
        let text = std::fs::read_to_string(&path).map_err(|e| usage(&e))?;
        let file: Self = serde_json::from_str(&text).map_err(|e| usage(&e))?;
        file.check().map_err(|e| usage(&e))?;
        Ok(file)
    }

    /// The weights file of a model folder.
    fn weights(dir: &Path) -> PathBuf {
        dir.join("weights.safetensors")
    }
}
