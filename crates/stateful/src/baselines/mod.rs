//! The training-free accelerators the paper compares the stateful runtime with, each a mode of
//! the same engine on the same frozen model, noise and DiT clock: their parameters
//! (`[profile.baselines]`, one table per method) and the rules that define them. The engine
//! runs them (`engine/` holds one file of glue per method).
//!
//! - [`rti_dp`]: warm-started replans of a few steps, one action executed per replan;
//! - [`rtc`]: real-time chunking — the executing prefix frozen, the rest inpainted by
//!   vector–Jacobian-product guidance through the DiT;
//! - [`vla_cache`]: hidden states and keys/values of static, task-irrelevant observation
//!   tokens reused from the previous replan;
//! - [`bac`]: per-layer update schedules within a replan (residuals reused between updates).
//!
//! docs/baselines.md gives the sources of every choice.

pub mod bac;
pub mod rtc;
pub mod rti_dp;
pub mod vla_cache;

use serde::{Deserialize, Serialize};

pub use bac::BacProfile;
pub use rtc::RtcProfile;
pub use rti_dp::RtiDpProfile;
pub use vla_cache::VlaCacheProfile;

/// The algorithm a replan runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Native inference with the profile's mechanisms (TR, OR, RR) switched as it says.
    #[default]
    Wamachine,
    RtiDp,
    Rtc,
    VlaCache,
    Bac,
}

impl Method {
    /// The JSON mode key of the method (`wamachine` for the runtime's own modes).
    pub fn key(&self) -> &'static str {
        match self {
            Method::Wamachine => "wamachine",
            Method::RtiDp => "rti_dp",
            Method::Rtc => "rtc",
            Method::VlaCache => "vla_cache",
            Method::Bac => "bac",
        }
    }
}

/// `[profile.baselines]`: the parameters of each method the model has them for.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineProfiles {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rti_dp: Option<RtiDpProfile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rtc: Option<RtcProfile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vla_cache: Option<VlaCacheProfile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bac: Option<BacProfile>,
}
