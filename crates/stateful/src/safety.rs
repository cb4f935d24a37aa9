//! Safety against non-finite values: where they are detected ([`NonFiniteSource`]) and the event
//! that is counted and logged ([`NonFiniteEvent`]). With the feature `faults`, the tests inject
//! NaN at the points where these values are produced (`Fault`, `Engine::inject`).
//!
//! Detection happens *before* a value can be reused or emitted, with reads the loop does anyway
//! or one fused read:
//!
//! | source | checked when | read |
//! |---|---|---|
//! | model output (every track) and the freshly stored p_a, R_a | after every DiT call | one flag vector per step |
//! | retained p_a, R_a | at every RR gate | fused into the gate read (Σp_a², flag of R_a) |
//! | x̄, d | when a replan is initialized from them | one flag vector per TR init |
//! | retained prefix latent + solver history | at rebinding, before `resume` | one flag vector |
//! | action chunk | before it is returned | the action result read itself |
//!
//! On detection the replan restarts from fresh noise with the native step count under the real
//! condition, every retained state (TR, RR, prefix) is dropped, κ resets, and the event is
//! recorded in the replan's metrics and the trace and logged (`tracing::warn!`). A non-finite
//! value inside that fallback is an [`crate::EngineError::Unrecoverable`]: no action is returned.

use std::fmt;

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

/// Where a non-finite value was found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NonFiniteSource {
    /// A solver model output of a DiT call.
    ModelOutput,
    /// The hidden state of the current step (its probe residual p_i).
    Hidden,
    /// The retained endpoint x̄ of a track.
    Endpoint,
    /// The retained direction d of a track.
    Direction,
    /// The retained middle residual R_a.
    MiddleResidual,
    /// The retained probe residual p_a.
    ProbeResidual,
    /// The retained solver state of a prefix (latent or history x0).
    SolverHistory,
    /// The action chunk of the readout.
    Action,
}

impl fmt::Display for NonFiniteSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            NonFiniteSource::ModelOutput => "model output",
            NonFiniteSource::Hidden => "hidden state",
            NonFiniteSource::Endpoint => "retained endpoint x̄",
            NonFiniteSource::Direction => "retained direction d",
            NonFiniteSource::MiddleResidual => "retained middle residual R_a",
            NonFiniteSource::ProbeResidual => "retained probe residual p_a",
            NonFiniteSource::SolverHistory => "retained solver state",
            NonFiniteSource::Action => "action chunk",
        })
    }
}

/// One detection.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct NonFiniteEvent {
    pub source: NonFiniteSource,
    /// The replan it belongs to (a prefix belongs to the replan it anticipates).
    pub replan: usize,
    pub branch: Option<usize>,
    pub track: Option<usize>,
    pub stage: Option<usize>,
    /// Detected while an anticipatory prefix ran.
    pub anticipatory: bool,
}

impl fmt::Display for NonFiniteEvent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "non-finite {} in replan {}", self.source, self.replan)?;
        if let Some(b) = self.branch {
            write!(f, ", branch {b}")?;
        }
        if let Some(t) = self.track {
            write!(f, ", track {t}")?;
        }
        if let Some(s) = self.stage {
            write!(f, ", stage {s}")?;
        }
        if self.anticipatory {
            f.write_str(" (anticipatory prefix)")?;
        }
        Ok(())
    }
}

/// Whether a fault fires in the anticipatory prefix or in the foreground of its replan.
#[cfg(feature = "faults")]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum During {
    Prefix,
    Foreground,
}

/// What a [`Fault`] overwrites with NaN.
#[cfg(feature = "faults")]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultTarget {
    /// The model output of `track` at the step of `branch` entering `stage`.
    ModelOutput { branch: usize, track: usize, stage: usize, during: During },
    /// x̄ of a track, right after it is retained at the end of the replan.
    Endpoint { branch: usize, track: usize },
    /// d of a track, right after it is retained at the end of the replan.
    Direction { branch: usize, track: usize },
    /// R_a of a branch, right after the layer state is first stored in the replan.
    MiddleResidual { branch: usize, during: During },
    /// p_a of a branch, right after the layer state is first stored in the replan.
    ProbeResidual { branch: usize, during: During },
    /// The retained prefix state of a track (its history x0 if it has one, else its latent),
    /// right after the prefix of the replan ends.
    SolverHistory { branch: usize, track: usize },
    /// The action chunk returned by the readout.
    Action,
}

/// A one-shot NaN injection at a point of replan `replan` (tests and robustness checks).
#[cfg(feature = "faults")]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fault {
    pub replan: usize,
    pub target: FaultTarget,
}

/// A tensor of NaNs shaped and typed like `t`.
#[cfg(feature = "faults")]
pub fn nan_like(t: &Tensor) -> candle_core::Result<Tensor> {
    Tensor::full(f32::NAN, t.shape(), t.device())?.to_dtype(t.dtype())
}

/// Reads the finiteness of several tensors in one transfer; `true` = finite.
pub fn finite_flags(tensors: &[&Tensor]) -> candle_core::Result<Vec<bool>> {
    if tensors.is_empty() {
        return Ok(Vec::new());
    }
    let flags =
        tensors.iter().map(|t| crate::residual_rescale::finite_flag(t)).collect::<candle_core::Result<Vec<_>>>()?;
    Ok(Tensor::stack(&flags, 0)?.to_dtype(DType::F32)?.to_vec1::<f32>()?.into_iter().map(|v| v == 0.0).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn flags() {
        let a = Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap();
        let b = Tensor::new(&[1.0f64, f64::INFINITY], &Device::Cpu).unwrap();
        let c = nan_like(&a).unwrap();
        assert_eq!(c.dtype(), DType::F32);
        assert_eq!(finite_flags(&[&a, &b, &c]).unwrap(), vec![true, false, false]);
        assert_eq!(finite_flags(&[]).unwrap(), Vec::<bool>::new());
        let ev = NonFiniteEvent {
            source: NonFiniteSource::MiddleResidual,
            replan: 3,
            branch: Some(1),
            track: None,
            stage: Some(6),
            anticipatory: true,
        };
        assert_eq!(
            ev.to_string(),
            "non-finite retained middle residual R_a in replan 3, branch 1, stage 6 (anticipatory prefix)"
        );
    }
}
