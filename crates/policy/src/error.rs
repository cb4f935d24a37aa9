//! [`PolicyError`]: what failed, naming the camera, state index, statistics field or stage.

use wamachine_stateful::{EngineError, ModelError};

/// Result of this crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;

/// Why an observation could not become an action chunk.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A camera image has the wrong size or channels, or a pixel operation was impossible.
    #[error("camera `{camera}`: {reason}")]
    Image { camera: String, reason: String },
    /// The observation lacks a camera the model needs.
    #[error("observation has no camera `{camera}` (this model reads {expected})")]
    MissingCamera { camera: String, expected: String },
    /// The robot state has the wrong length or a non-finite entry.
    #[error("robot state: {reason}")]
    State { reason: String },
    /// A dataset statistics file is missing, unreadable, or lacks a field.
    #[error("dataset statistics {source_name}: {reason}")]
    Stats { source_name: String, reason: String },
    /// `act` before `reset`, and similar misuse.
    #[error("{0}")]
    Usage(String),
    /// The text encoder or its tokenizer.
    #[error("text encoder: {0}")]
    Text(Box<wamachine_text::CacheError>),
    /// The tokenizer file of a text encoder.
    #[error("tokenizer: {0}")]
    Tokenizer(Box<wamachine_text::TokenizerError>),
    /// The VLM processor (Motus).
    #[error("VLM processor: {0}")]
    Vlm(Box<wamachine_qwen3vl::ProcessorError>),
    /// The stateful engine (it names the model and the stage).
    #[error(transparent)]
    Engine(Box<EngineError>),
    /// A model-side step outside the engine.
    #[error("{0}")]
    Model(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl PolicyError {
    pub fn image(camera: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Image { camera: camera.into(), reason: reason.into() }
    }

    pub fn state(reason: impl Into<String>) -> Self {
        Self::State { reason: reason.into() }
    }

    pub fn stats(source_name: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Stats { source_name: source_name.into(), reason: reason.into() }
    }
}

impl From<wamachine_text::CacheError> for PolicyError {
    fn from(e: wamachine_text::CacheError) -> Self {
        PolicyError::Text(Box::new(e))
    }
}

impl From<wamachine_text::TokenizerError> for PolicyError {
    fn from(e: wamachine_text::TokenizerError) -> Self {
        PolicyError::Tokenizer(Box::new(e))
    }
}

impl From<wamachine_qwen3vl::ProcessorError> for PolicyError {
    fn from(e: wamachine_qwen3vl::ProcessorError) -> Self {
        PolicyError::Vlm(Box::new(e))
    }
}

impl From<EngineError> for PolicyError {
    fn from(e: EngineError) -> Self {
        PolicyError::Engine(Box::new(e))
    }
}

impl From<ModelError> for PolicyError {
    fn from(e: ModelError) -> Self {
        PolicyError::Model(e.to_string())
    }
}

/// A [`PolicyError`] inside the engine's model boundary.
pub(crate) fn model_err(e: impl std::fmt::Display) -> ModelError {
    ModelError::msg(e.to_string())
}
