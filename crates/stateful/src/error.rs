//! Errors: what a model implementation reports ([`ModelError`]) and what the engine reports
//! ([`EngineError`]). A non-finite value is *not* an error while it can be recovered from (the
//! replan falls back to fresh noise); it becomes [`EngineError::Unrecoverable`] only when the
//! fallback itself produces one.

use std::fmt;

use crate::profile::ProfileError;
use crate::safety::NonFiniteEvent;

/// An error raised by a [`crate::WamModel`] implementation. Converts from candle and solver
/// errors so implementations can use `?`; anything else goes through [`ModelError::msg`].
pub struct ModelError(Box<dyn std::error::Error + Send + Sync>);

impl ModelError {
    /// An error from a message.
    pub fn msg(message: impl fmt::Display) -> Self {
        Self(message.to_string().into())
    }

    /// Wraps any error.
    pub fn new(error: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self(Box::new(error))
    }

    /// The wrapped error.
    pub fn inner(&self) -> &(dyn std::error::Error + Send + Sync + 'static) {
        self.0.as_ref()
    }
}

impl fmt::Debug for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(&self.0, f)
    }
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(&self.0, f)
    }
}

impl std::error::Error for ModelError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.0.source()
    }
}

impl From<candle_core::Error> for ModelError {
    fn from(e: candle_core::Error) -> Self {
        Self(Box::new(e))
    }
}

impl From<wamachine_solver::SolverError> for ModelError {
    fn from(e: wamachine_solver::SolverError) -> Self {
        Self(Box::new(e))
    }
}

impl From<String> for ModelError {
    fn from(e: String) -> Self {
        Self(e.into())
    }
}

impl From<&str> for ModelError {
    fn from(e: &str) -> Self {
        Self(e.into())
    }
}

/// Result of the model-trait methods.
pub type ModelResult<T> = std::result::Result<T, ModelError>;

/// Everything the engine and the episode driver can fail with.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Profile(#[from] ProfileError),
    /// The profile does not fit the model it is bound to.
    #[error("profile does not fit model `{model}`: {reason}")]
    Mismatch { model: String, reason: String },
    /// A model-trait call failed.
    #[error("model `{model}` failed in {during}: {source}")]
    Model { model: String, during: String, source: ModelError },
    /// A solver call failed for a reason other than a non-finite model output.
    #[error("solver failed in {during}: {source}")]
    Solver { during: String, source: wamachine_solver::SolverError },
    /// A tensor operation of the engine itself failed.
    #[error("tensor operation failed in {during}: {source}")]
    Tensor { during: String, source: candle_core::Error },
    /// Non-finite values came back although the replan had already fallen back to fresh noise
    /// with no retained state: no action is returned.
    #[error("replan {replan}: non-finite values persist after the fresh-noise fallback ({event})")]
    Unrecoverable { replan: usize, event: NonFiniteEvent },
    /// A state-machine transition that the replan protocol does not allow.
    #[error(transparent)]
    Transition(#[from] crate::machine::TransitionError),
    /// The worker thread of a concurrent episode died or hung up.
    #[error("episode worker: {0}")]
    Worker(String),
    /// An API call out of order (e.g. `act` after `finish`).
    #[error("{0}")]
    Usage(String),
}

/// Result of the engine and episode calls.
pub type Result<T> = std::result::Result<T, EngineError>;

/// Attaches "what was being done" to tensor and solver errors inside the engine.
pub(crate) trait During<T> {
    fn during(self, what: &str) -> Result<T>;
}

impl<T> During<T> for std::result::Result<T, candle_core::Error> {
    fn during(self, what: &str) -> Result<T> {
        self.map_err(|source| EngineError::Tensor { during: what.to_string(), source })
    }
}

impl<T> During<T> for std::result::Result<T, wamachine_solver::SolverError> {
    fn during(self, what: &str) -> Result<T> {
        self.map_err(|source| EngineError::Solver { during: what.to_string(), source })
    }
}
