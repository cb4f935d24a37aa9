//! Typed solver errors: what failed, at which stage, what was expected.

use candle_core::DType;

/// Everything a solver call can reject. No solver call panics on bad input.
#[derive(Debug, thiserror::Error)]
pub enum SolverError {
    /// A schedule parameter is outside its domain.
    #[error("invalid solver config: `{field}` = {value}, expected {expected}")]
    InvalidConfig { field: &'static str, value: String, expected: &'static str },
    /// An entry stage or a state's stage lies outside the schedule.
    #[error("stage {stage} is out of range: valid stages are 0..{limit}")]
    StageOutOfRange { stage: usize, limit: usize },
    /// `step` on a state that has already passed the last stage.
    #[error("the trajectory is finished (stage {stage} of {num_stages}): nothing left to step")]
    Finished { stage: usize, num_stages: usize },
    /// `sample` on a state that has not passed the last stage yet.
    #[error("the trajectory is not finished: the state enters stage {stage} of {num_stages}")]
    NotFinished { stage: usize, num_stages: usize },
    /// The model output (or a history tensor) does not have the latent's shape.
    #[error("{what} has shape {got:?}, but the latent has shape {latent:?}")]
    ShapeMismatch { what: &'static str, got: Vec<usize>, latent: Vec<usize> },
    /// A post-step hook returned a latent of another dtype than the state's.
    #[error("{what} has dtype {got:?}, but the state holds {expected:?}")]
    DTypeMismatch { what: &'static str, got: DType, expected: DType },
    /// A latent or model output that is not floating point.
    #[error("{what} has dtype {dtype:?}; a floating-point dtype (f16, bf16, f32, f64) is required")]
    UnsupportedDType { what: &'static str, dtype: DType },
    /// The model output of a stage holds NaN or ±inf (only with the finite check on).
    #[error("model output of stage {stage} has {count} non-finite values")]
    NonFinite { stage: usize, count: usize },
    /// A retained state whose history this solver cannot continue from.
    #[error("state at stage {stage} has an unusable history: {reason}")]
    InvalidHistory { stage: usize, reason: &'static str },
    /// A tensor operation failed (device mismatch, out of memory, a failing post-step hook, …).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, SolverError>;
