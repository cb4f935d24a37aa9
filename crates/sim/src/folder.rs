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

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Sized {
        size: usize,
    }

    impl ModelFolder for Sized {
        fn check(&self) -> Result<(), String> {
            match self.size {
                0 => Err("size 0 is empty".into()),
                _ => Ok(()),
            }
        }
    }

    #[test]
    fn config_json_is_read_checked_and_named_in_every_error() {
        let dir = std::env::temp_dir().join(format!("wamachine-folder-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("config.json");
        let named = |e: PolicyError| {
            let e = e.to_string();
            assert!(e.starts_with(&format!("{}: ", path.display())), "{e}");
            e
        };
        named(Sized::read(&dir).unwrap_err());
        for (text, error) in [(r#"{"size": 0}"#, "size 0 is empty"), (r#"{"sise": 3}"#, "unknown field `sise`")] {
            std::fs::write(&path, text).unwrap();
            let e = named(Sized::read(&dir).unwrap_err());
            assert!(e.contains(error), "{e}");
        }
        std::fs::write(&path, r#"{"size": 3}"#).unwrap();
        assert_eq!(Sized::read(&dir).unwrap(), Sized { size: 3 });
        assert_eq!(Sized::weights(&dir), dir.join("weights.safetensors"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
