//! Per-model WAMachine profiles: the `[profile]` table of `models/<id>.toml`, parsed into typed
//! structs, validated with errors that name the bad field, overridable with `key=value` strings.
//!
//! The numbers are the paper's tables (docs/specs/wamachine-profiles.md §3–§5) plus the
//! CONVENTIONS.md defaults for what the paper leaves open; every one is a field here.
//!
//! ```toml
//! [profile.mechanisms]            # ablation switches (paper: w/o TR, w/o OR, w/o RR)
//! tr = true
//! or = true
//! rr = true
//!
//! [profile.rr]                    # §3: α = clamp(mean(p_i⊙p_a)/max(mean(p_a²), eps), α_min, α_max)
//! gamma_cos = 0.984               # reuse iff cos ≥ γ_cos …
//! gamma_fit = 0.176               # … and ‖p_i − α p_a‖/‖p_i‖ ≤ γ_fit, for every stream
//! alpha_min = 1.0
//! alpha_max = 1.25
//! eps = 1e-8
//! force = "natural"               # natural | accept | reject | rate:<p>
//! reset_on_rebind = false
//!
//! [profile.or]                    # §5: S = sqrt(Σ w e² / Σ w), accept iff S < τ and κ < κ_max
//! tau = 0.12
//! kappa_max = 3
//! force = "natural"
//! kappa_reset = "every_refresh"   # every_refresh | forced_only
//! predicted_frame = "generated"   # generated | nearest | last
//! component = [ { name = "state", weight = 0.5, scale = 1.0, floor = 0.0 }, … ]
//!
//! [[profile.branch]]              # one per model branch, in execution order
//! name = "joint"
//! split = { q = 2, s = 4, e = 24, L = 28 }
//! stages = 5                      # native stages n
//! entry_stage = 2                 # TR entry b0
//! retain_stage = 3                # TR retain r
//! steps = { first = 5, prefix = 1, rebound = 2, refresh = 3 }   # §4 ("a+b" = prefix+rebound)
//! rr_paths = ["first", "prefix", "refresh"]
//! track = [ { name = "joint", remap = true, shift = 0, scope = "4.." } ]
//! ```

use std::collections::BTreeSet;
use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};
use wamachine_core::LayerSplit;

use crate::baselines::{BaselineProfiles, Method};
use crate::machine::PathKind;

/// A profile problem: which field (a dotted path such as `profile.rr.gamma_cos` or
/// `profile.branch[video].split`, or the file / override that failed to parse) and why.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct ProfileError {
    pub field: String,
    pub message: String,
}

impl ProfileError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self { field: field.into(), message: message.into() }
    }
}

type PResult<T> = std::result::Result<T, ProfileError>;

/// The three mechanisms, each switchable (ablations).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mechanisms {
    /// Trajectory Remapping (off: every replan from fresh noise with the native step count).
    pub tr: bool,
    /// Observation Rebinding (off: no anticipatory prefix).
    pub or: bool,
    /// Residual Rescaling (off: every step evaluates all layers).
    pub rr: bool,
}

impl Default for Mechanisms {
    fn default() -> Self {
        Self { tr: true, or: true, rr: true }
    }
}

/// The evaluation modes of the bench/eval JSON (CONVENTIONS "Names"): the runtime's own
/// (native, stateful, the ablations) and the paper's baseline accelerators
/// ([`crate::baselines`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Everything off: the model's native inference.
    Native,
    /// Everything on.
    Stateful,
    NoTr,
    NoOr,
    NoRr,
    RtiDp,
    Rtc,
    VlaCache,
    Bac,
}

impl Mode {
    pub const ALL: [Mode; 9] = [
        Mode::Native,
        Mode::Stateful,
        Mode::NoTr,
        Mode::NoOr,
        Mode::NoRr,
        Mode::RtiDp,
        Mode::Rtc,
        Mode::VlaCache,
        Mode::Bac,
    ];

    /// The ablation table: native, stateful and each mechanism switched off.
    pub const ABLATION: [Mode; 5] = [Mode::Native, Mode::Stateful, Mode::NoTr, Mode::NoOr, Mode::NoRr];

    /// The paper's comparison: native, stateful and the four baseline accelerators.
    pub const COMPARE: [Mode; 6] = [Mode::Native, Mode::Stateful, Mode::RtiDp, Mode::Rtc, Mode::VlaCache, Mode::Bac];

    /// The JSON mode key.
    pub fn key(&self) -> &'static str {
        match self {
            Mode::Native => "native",
            Mode::Stateful => "stateful",
            Mode::NoTr => "no_tr",
            Mode::NoOr => "no_or",
            Mode::NoRr => "no_rr",
            Mode::RtiDp | Mode::Rtc | Mode::VlaCache | Mode::Bac => self.method().key(),
        }
    }

    /// The mechanism switches of the mode (all off for a baseline accelerator).
    pub fn mechanisms(&self) -> Mechanisms {
        let on = Mechanisms::default();
        match self {
            Mode::Stateful => on,
            Mode::NoTr => Mechanisms { tr: false, ..on },
            Mode::NoOr => Mechanisms { or: false, ..on },
            Mode::NoRr => Mechanisms { rr: false, ..on },
            Mode::Native | Mode::RtiDp | Mode::Rtc | Mode::VlaCache | Mode::Bac => {
                Mechanisms { tr: false, or: false, rr: false }
            }
        }
    }

    /// The algorithm of the mode's replans.
    pub fn method(&self) -> Method {
        match self {
            Mode::RtiDp => Method::RtiDp,
            Mode::Rtc => Method::Rtc,
            Mode::VlaCache => Method::VlaCache,
            Mode::Bac => Method::Bac,
            _ => Method::Wamachine,
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = ProfileError;
    fn from_str(s: &str) -> PResult<Self> {
        Mode::ALL.into_iter().find(|m| m.key() == s).ok_or_else(|| {
            let keys: Vec<&str> = Mode::ALL.iter().map(Mode::key).collect();
            ProfileError::new("mode", format!("unknown mode `{s}`, expected one of {}", keys.join(", ")))
        })
    }
}

/// How a gate's outcome is decided. The gate statistics are computed and reported in every
/// case; forcing only replaces the verdict.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum GateForce {
    /// The gate's own test decides.
    #[default]
    Natural,
    /// Always accept (RR: reuse whenever layer state exists; OR: accept while κ < κ_max).
    AlwaysAccept,
    /// Always reject.
    AlwaysReject,
    /// Accept with probability p: a deterministic Bernoulli draw seeded by (episode seed, episode,
    /// replan, branch, stage) — for timing runs at the paper's acceptance rates.
    Rate(f64),
}

impl fmt::Display for GateForce {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GateForce::Natural => f.write_str("natural"),
            GateForce::AlwaysAccept => f.write_str("accept"),
            GateForce::AlwaysReject => f.write_str("reject"),
            GateForce::Rate(p) => write!(f, "rate:{p}"),
        }
    }
}

impl std::str::FromStr for GateForce {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "natural" => Ok(GateForce::Natural),
            "accept" => Ok(GateForce::AlwaysAccept),
            "reject" => Ok(GateForce::AlwaysReject),
            _ => match s.strip_prefix("rate:") {
                Some(p) => p
                    .trim()
                    .parse::<f64>()
                    .map(GateForce::Rate)
                    .map_err(|_| format!("`{s}`: the rate must be a number")),
                None => Err(format!("unknown gate force `{s}`, expected natural, accept, reject or rate:<p>")),
            },
        }
    }
}

impl Serialize for GateForce {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for GateForce {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// A range of slots along a track's time axis: `"4..9"`, `"1.."` (to the end), `".."` (all).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct SlotRange {
    pub start: usize,
    /// `None` = to the last slot.
    pub end: Option<usize>,
}

impl SlotRange {
    pub const ALL: SlotRange = SlotRange { start: 0, end: None };

    /// The concrete range for a track with `slots` slots, or a message.
    pub fn resolve(&self, slots: usize) -> Result<std::ops::Range<usize>, String> {
        let end = self.end.unwrap_or(slots);
        if self.start < end && end <= slots {
            Ok(self.start..end)
        } else {
            Err(format!("scope {self} is empty or outside the track's {slots} slots"))
        }
    }
}

impl fmt::Display for SlotRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.start, self.end) {
            (0, None) => f.write_str(".."),
            (s, None) => write!(f, "{s}.."),
            (s, Some(e)) => write!(f, "{s}..{e}"),
        }
    }
}

impl std::str::FromStr for SlotRange {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (a, b) =
            s.split_once("..").ok_or_else(|| format!("slot range `{s}`: expected `start..end`, `start..` or `..`"))?;
        let num =
            |x: &str| x.trim().parse::<usize>().map_err(|_| format!("slot range `{s}`: `{x}` is not a slot index"));
        let start = if a.trim().is_empty() { 0 } else { num(a)? };
        let end = if b.trim().is_empty() { None } else { Some(num(b)?) };
        if let Some(e) = end {
            if e <= start {
                return Err(format!("slot range `{s}` is empty"));
            }
        }
        Ok(SlotRange { start, end })
    }
}

impl Serialize for SlotRange {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for SlotRange {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Which refreshes reset the κ streak (CONVENTIONS default: every refresh under the real
/// condition, after a rejected prefix and after a forced refresh alike).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KappaReset {
    #[default]
    EveryRefresh,
    /// Only a forced refresh (κ reached κ_max) or a fallback resets κ; a rejected prefix keeps it.
    ForcedOnly,
}

/// Which decoded frame ψ uses for the predicted observation (information for the model's
/// `forecast`; CONVENTIONS: Fast-WAM the frame nearest the next observation time, Motus the
/// last decoded future frame, Cosmos its generated future views).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictedFrame {
    #[default]
    Generated,
    Nearest,
    Last,
}

/// Residual Rescaling gate and bounds (§3). One gate for every branch of the model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RrProfile {
    /// γ_cos: minimum cosine between the probe residual and the retained one.
    pub gamma_cos: f64,
    /// γ_fit: maximum relative fit error `‖p_i − α p_a‖₂ / ‖p_i‖₂`.
    pub gamma_fit: f64,
    #[serde(default = "default_alpha_min")]
    pub alpha_min: f64,
    #[serde(default = "default_alpha_max")]
    pub alpha_max: f64,
    #[serde(default = "default_eps")]
    pub eps: f64,
    #[serde(default)]
    pub force: GateForce,
    /// Drop the layer state at rebinding, so the first step under the real condition is a full
    /// step (default false: the state carries over and the gate re-checks it under the real
    /// condition).
    #[serde(default)]
    pub reset_on_rebind: bool,
}

fn default_alpha_min() -> f64 {
    1.0
}
fn default_alpha_max() -> f64 {
    1.25
}
fn default_eps() -> f64 {
    1e-8
}
fn default_one() -> f64 {
    1.0
}

/// One weighted, normalized component of the OR consistency score (§5):
/// `e_m = sqrt(mean(((û − u)/δ)²))`, δ = `max(scale · model δ, floor)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrComponent {
    pub name: String,
    pub weight: f64,
    #[serde(default = "default_one")]
    pub scale: f64,
    #[serde(default)]
    pub floor: f64,
}

/// Observation Rebinding (§2, §5).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrProfile {
    /// τ: accept iff S < τ (and κ < κ_max).
    pub tau: f64,
    /// κ_max: the longest streak of accepted prefixes; reaching it forces a refresh and skips
    /// the next prefix.
    pub kappa_max: u32,
    #[serde(default)]
    pub force: GateForce,
    #[serde(default)]
    pub kappa_reset: KappaReset,
    #[serde(default)]
    pub predicted_frame: PredictedFrame,
    pub component: Vec<OrComponent>,
}

/// The layer split as written in the file (`{ q, s, e, L }`), validated into a [`LayerSplit`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitSpec {
    pub q: usize,
    pub s: usize,
    pub e: usize,
    #[serde(rename = "L")]
    pub l: usize,
}

impl SplitSpec {
    pub fn layer_split(&self) -> Result<LayerSplit, String> {
        LayerSplit::new(self.q, self.s, self.e, self.l).map_err(|e| e.to_string())
    }
}

/// Denoising steps per execution path (§4). `prefix + rebound` is the accepted-prefix path
/// ("a+b": `prefix` anticipatory steps under the predicted condition, `rebound` under the real
/// one); `refresh` the path from the TR init; `first` the native count.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Steps {
    pub first: usize,
    pub prefix: usize,
    pub rebound: usize,
    pub refresh: usize,
}

/// Trajectory Remapping of one track (§1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackProfile {
    pub name: String,
    /// Whether the track is remapped (Motus video: false, fresh noise at σ_b0).
    pub remap: bool,
    /// Slots the endpoint and direction move towards the front (Fast-WAM action: 10).
    #[serde(default)]
    pub shift: usize,
    /// The normalization scope of d and the slots that carry trajectory information
    /// (CONVENTIONS: Cosmos generated frames, video frames 1.., whole action chunks).
    #[serde(default)]
    pub scope: SlotRange,
}

/// One branch of the model (§3, §4, TR stages of §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BranchProfile {
    pub name: String,
    pub split: SplitSpec,
    /// Native solver stages n.
    pub stages: usize,
    /// TR entry stage b0.
    pub entry_stage: usize,
    /// TR retain stage r (σ_r > 0).
    pub retain_stage: usize,
    pub steps: Steps,
    /// The execution paths on which Residual Rescaling runs (Motus: only `prefix`).
    pub rr_paths: Vec<PathKind>,
    pub track: Vec<TrackProfile>,
}

impl BranchProfile {
    /// The validated split (the profile must have passed [`Profile::validate`]).
    pub fn layer_split(&self) -> LayerSplit {
        self.split.layer_split().expect("validated profile")
    }

    /// The stage at which an accepted prefix is rebound to the real condition: `b0 + prefix`
    /// (also with TR off, where the prefix starts at stage 0: CONVENTIONS `no_tr`).
    pub fn rebind_stage(&self) -> usize {
        self.entry_stage + self.steps.prefix
    }

    pub fn rr_on(&self, path: PathKind) -> bool {
        self.rr_paths.contains(&path)
    }
}

/// A model's WAMachine profile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    #[serde(default)]
    pub mechanisms: Mechanisms,
    /// The algorithm of every replan (a baseline accelerator runs with the mechanisms off).
    #[serde(default)]
    pub method: Method,
    pub rr: RrProfile,
    pub or: OrProfile,
    pub branch: Vec<BranchProfile>,
    /// The parameters of the baseline accelerators ([`crate::baselines`]).
    #[serde(default)]
    pub baselines: BaselineProfiles,
}

impl Profile {
    /// Parses the `[profile]` table of a model file (`models/<id>.toml`) and validates it.
    /// Other top-level keys (`id`, `[model]`) are left to their owners.
    pub fn from_model_toml(text: &str) -> PResult<Self> {
        let table: toml::Table = toml::from_str(text).map_err(|e| ProfileError::new("model file", e.to_string()))?;
        let value =
            table.get("profile").ok_or_else(|| ProfileError::new("profile", "the file has no [profile] table"))?;
        Self::from_value(value.clone())
    }

    /// Parses the body of a `[profile]` table (without the `profile.` prefix) and validates it.
    pub fn from_profile_toml(text: &str) -> PResult<Self> {
        let value: toml::Value = toml::from_str(text).map_err(|e| ProfileError::new("profile", e.to_string()))?;
        Self::from_value(value)
    }

    /// Reads `path` (a model file) with [`Profile::from_model_toml`].
    pub fn from_file(path: impl AsRef<Path>) -> PResult<Self> {
        let path = path.as_ref();
        let text =
            std::fs::read_to_string(path).map_err(|e| ProfileError::new(path.display().to_string(), e.to_string()))?;
        Self::from_model_toml(&text)
            .map_err(|e| ProfileError::new(format!("{}: {}", path.display(), e.field), e.message))
    }

    /// `models_dir/<id>.toml`.
    pub fn for_model(models_dir: impl AsRef<Path>, id: &str) -> PResult<Self> {
        Self::from_file(models_dir.as_ref().join(format!("{id}.toml")))
    }

    fn from_value(value: toml::Value) -> PResult<Self> {
        let profile: Profile =
            value.try_into().map_err(|e: toml::de::Error| ProfileError::new("profile", e.message().to_string()))?;
        profile.validate()?;
        Ok(profile)
    }

    /// The branch profile named `name`.
    pub fn branch(&self, name: &str) -> Option<&BranchProfile> {
        self.branch.iter().find(|b| b.name == name)
    }

    /// The profile with every baseline table it lacks taken from `defaults` (a model folder's
    /// profile completed by its architecture's `models/<id>.toml`).
    pub fn with_missing_baselines(mut self, defaults: &BaselineProfiles) -> Self {
        let b = &mut self.baselines;
        b.rti_dp = b.rti_dp.take().or_else(|| defaults.rti_dp.clone());
        b.rtc = b.rtc.take().or_else(|| defaults.rtc.clone());
        b.vla_cache = b.vla_cache.take().or_else(|| defaults.vla_cache.clone());
        b.bac = b.bac.take().or_else(|| defaults.bac.clone());
        self
    }

    /// Sets the mechanism switches and the method of an evaluation mode.
    pub fn with_mode(mut self, mode: Mode) -> Self {
        self.mechanisms = mode.mechanisms();
        self.method = mode.method();
        self
    }

    /// Applies one `key=value` override and re-validates. Keys are the dotted paths of the
    /// `[profile]` table, array entries addressed by name: `rr.gamma_cos=0.9`, `or.tau=0.2`,
    /// `or.force=rate:0.838`, `mechanisms.tr=false`, `branch.video.split.q=3`,
    /// `branch.action.track.action.shift=2`, `branch.joint.track.joint.scope=1..`,
    /// `or.component.state.weight=0.5`, `baselines.rtc.delay=3`; plus `mode=no_tr` (any
    /// [`Mode`] key).
    /// Values are TOML values (`0.9`, `true`, `{ q = 1, s = 2, e = 3, L = 4 }`); anything that
    /// does not parse as one is taken as a string. On error the profile is unchanged.
    pub fn apply_override(&mut self, assignment: &str) -> PResult<()> {
        self.apply_overrides([assignment])
    }

    /// Applies several overrides in order, then validates once, so that fields which must agree
    /// (e.g. `branch.joint.entry_stage` and `branch.joint.steps`) can change together. On error
    /// the profile is unchanged.
    pub fn apply_overrides<'a>(&mut self, assignments: impl IntoIterator<Item = &'a str>) -> PResult<()> {
        let mut tree = toml::Value::try_from(&*self).map_err(|e| ProfileError::new("profile", e.to_string()))?;
        let mut last = String::from("profile");
        for assignment in assignments {
            last = set_override(&mut tree, assignment)?;
        }
        let updated: Profile =
            tree.try_into().map_err(|e: toml::de::Error| ProfileError::new(last, e.message().to_string()))?;
        updated.validate()?;
        *self = updated;
        Ok(())
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> PResult<()> {
        let rr = &self.rr;
        let f = |name: &str| format!("profile.rr.{name}");
        if !(-1.0..=1.0).contains(&rr.gamma_cos) {
            return Err(ProfileError::new(f("gamma_cos"), format!("must be in [-1, 1], got {}", rr.gamma_cos)));
        }
        finite_at_least(&f("gamma_fit"), rr.gamma_fit, 0.0)?;
        if !rr.alpha_min.is_finite() {
            return Err(ProfileError::new(f("alpha_min"), format!("must be finite, got {}", rr.alpha_min)));
        }
        if !(rr.alpha_max.is_finite() && rr.alpha_max >= rr.alpha_min) {
            return Err(ProfileError::new(
                f("alpha_max"),
                format!("must be finite and ≥ alpha_min ({}), got {}", rr.alpha_min, rr.alpha_max),
            ));
        }
        if !(rr.eps.is_finite() && rr.eps > 0.0) {
            return Err(ProfileError::new(f("eps"), format!("must be finite and > 0, got {}", rr.eps)));
        }
        check_force(&f("force"), rr.force)?;

        let or = &self.or;
        let f = |name: &str| format!("profile.or.{name}");
        if !(or.tau.is_finite() && or.tau > 0.0) {
            return Err(ProfileError::new(f("tau"), format!("must be finite and > 0, got {}", or.tau)));
        }
        if or.kappa_max == 0 {
            return Err(ProfileError::new(f("kappa_max"), "must be ≥ 1, got 0"));
        }
        check_force(&f("force"), or.force)?;
        if or.component.is_empty() {
            return Err(ProfileError::new(f("component"), "needs at least one component"));
        }
        let mut names = BTreeSet::new();
        for c in &or.component {
            let g = |name: &str| format!("profile.or.component[{}].{name}", c.name);
            if c.name.is_empty() || !names.insert(c.name.as_str()) {
                return Err(ProfileError::new(
                    f("component"),
                    format!("component names must be unique and non-empty, got `{}`", c.name),
                ));
            }
            finite_at_least(&g("weight"), c.weight, 0.0)?;
            if !(c.scale.is_finite() && c.scale > 0.0) {
                return Err(ProfileError::new(g("scale"), format!("must be finite and > 0, got {}", c.scale)));
            }
            finite_at_least(&g("floor"), c.floor, 0.0)?;
        }
        if or.component.iter().map(|c| c.weight).sum::<f64>() <= 0.0 {
            return Err(ProfileError::new(f("component"), "the weights must not all be 0"));
        }

        if self.branch.is_empty() {
            return Err(ProfileError::new("profile.branch", "needs at least one branch"));
        }
        let mut names = BTreeSet::new();
        for (i, b) in self.branch.iter().enumerate() {
            if b.name.is_empty() || !names.insert(b.name.as_str()) {
                return Err(ProfileError::new(
                    "profile.branch",
                    format!("branch names must be unique and non-empty, got `{}`", b.name),
                ));
            }
            self.validate_branch(i, b)?;
        }
        self.validate_baselines()
    }

    /// The baseline tables present, and the one the method needs.
    fn validate_baselines(&self) -> PResult<()> {
        let b = &self.baselines;
        if self.method != Method::Wamachine {
            let m = self.mechanisms;
            if m.tr || m.or || m.rr {
                return Err(ProfileError::new(
                    "profile.method",
                    format!("{} runs with every mechanism off (tr, or, rr = false)", self.method.key()),
                ));
            }
            let present = match self.method {
                Method::RtiDp => b.rti_dp.is_some(),
                Method::Rtc => b.rtc.is_some(),
                Method::VlaCache => b.vla_cache.is_some(),
                Method::Bac => b.bac.is_some(),
                Method::Wamachine => true,
            };
            if !present {
                return Err(ProfileError::new(
                    format!("profile.baselines.{}", self.method.key()),
                    "the profile has no parameters for this method",
                ));
            }
        }
        let names: Vec<&str> = self.branch.iter().map(|x| x.name.as_str()).collect();
        let same_branches = |field: &str, got: Vec<&str>| -> PResult<()> {
            if got != names {
                return Err(ProfileError::new(
                    field,
                    format!("branches [{}] must be the profile's [{}]", got.join(", "), names.join(", ")),
                ));
            }
            Ok(())
        };
        if let Some(r) = &b.rti_dp {
            let f = |name: &str| format!("profile.baselines.rti_dp.{name}");
            if r.execute == 0 {
                return Err(ProfileError::new(f("execute"), "must be ≥ 1, got 0"));
            }
            same_branches(&f("branch"), r.branch.iter().map(|x| x.name.as_str()).collect())?;
            for (rb, bp) in r.branch.iter().zip(&self.branch) {
                let g = |name: &str| format!("profile.baselines.rti_dp.branch[{}].{name}", rb.name);
                if rb.entry_stage >= bp.stages {
                    let message = format!("must be < stages ({}), got {}", bp.stages, rb.entry_stage);
                    return Err(ProfileError::new(g("entry_stage"), message));
                }
                if rb.steps == 0 || rb.entry_stage + rb.steps > bp.stages {
                    let message = format!(
                        "must be in [1, stages − entry_stage] = [1, {}], got {}",
                        bp.stages - rb.entry_stage,
                        rb.steps
                    );
                    return Err(ProfileError::new(g("steps"), message));
                }
                if !rb.relaxation.is_finite() || rb.relaxation <= 0.0 {
                    return Err(ProfileError::new(
                        g("relaxation"),
                        format!("must be finite and > 0, got {}", rb.relaxation),
                    ));
                }
                let tracks: Vec<&str> = bp.track.iter().map(|t| t.name.as_str()).collect();
                let warm: Vec<&str> = rb.warm.keys().map(String::as_str).collect();
                let mut sorted = tracks.clone();
                sorted.sort_unstable();
                if warm != sorted {
                    let message =
                        format!("needs one entry per track [{}], got [{}]", tracks.join(", "), warm.join(", "));
                    return Err(ProfileError::new(g("warm"), message));
                }
            }
        }
        if let Some(r) = &b.rtc {
            let f = |name: &str| format!("profile.baselines.rtc.{name}");
            if r.execute == 0 || r.delay > r.execute {
                return Err(ProfileError::new(
                    f("execute"),
                    format!("must be ≥ max(1, delay = {}), got {}", r.delay, r.execute),
                ));
            }
            if !(r.max_guidance.is_finite() && r.max_guidance >= 0.0) {
                return Err(ProfileError::new(
                    f("max_guidance"),
                    format!("must be finite and ≥ 0, got {}", r.max_guidance),
                ));
            }
        }
        if let Some(v) = &b.vla_cache {
            let f = |name: &str| format!("profile.baselines.vla_cache.{name}");
            for (name, value, lo) in [
                ("similarity", v.similarity, -1.0),
                ("relevance", v.relevance, 0.0),
                ("strength", v.strength, 0.0),
                ("start_fraction", v.start_fraction, 0.0),
                ("relevance_layer_fraction", v.relevance_layer_fraction, 0.0),
            ] {
                if !(value.is_finite() && (lo..=1.0).contains(&value)) {
                    return Err(ProfileError::new(f(name), format!("must be in [{lo}, 1], got {value}")));
                }
            }
        }
        if let Some(c) = &b.bac {
            let f = |name: &str| format!("profile.baselines.bac.{name}");
            if c.updates == 0 {
                return Err(ProfileError::new(f("updates"), "must be ≥ 1, got 0"));
            }
            same_branches(&f("branch"), c.branch.iter().map(|x| x.name.as_str()).collect())?;
            for (cb, bp) in c.branch.iter().zip(&self.branch) {
                let g = format!("profile.baselines.bac.branch[{}].schedule", cb.name);
                let l = bp.split.l;
                if !cb.schedule.is_empty() && cb.schedule.len() != l {
                    return Err(ProfileError::new(
                        g,
                        format!("needs one entry per layer ({l}), got {}", cb.schedule.len()),
                    ));
                }
                for (layer, steps) in cb.schedule.iter().enumerate() {
                    if steps.first() != Some(&0)
                        || steps.windows(2).any(|w| w[0] >= w[1])
                        || steps.iter().any(|s| *s >= bp.stages)
                    {
                        let message = format!(
                            "layer {layer}: stages must rise from 0 and stay below {}, got {steps:?}",
                            bp.stages
                        );
                        return Err(ProfileError::new(g, message));
                    }
                }
            }
        }
        Ok(())
    }

    fn validate_branch(&self, index: usize, b: &BranchProfile) -> PResult<()> {
        let f = |name: &str| format!("profile.branch[{}].{name}", b.name);
        b.split.layer_split().map_err(|m| ProfileError::new(f("split"), m))?;
        if b.stages == 0 {
            return Err(ProfileError::new(f("stages"), "must be ≥ 1, got 0"));
        }
        if b.entry_stage >= b.stages {
            return Err(ProfileError::new(
                f("entry_stage"),
                format!("must be < stages ({}), got {}", b.stages, b.entry_stage),
            ));
        }
        if !(b.entry_stage..b.stages).contains(&b.retain_stage) {
            return Err(ProfileError::new(
                f("retain_stage"),
                format!("must be in [entry_stage, stages) = [{}, {}), got {}", b.entry_stage, b.stages, b.retain_stage),
            ));
        }
        let s = &b.steps;
        if s.first != b.stages {
            return Err(ProfileError::new(
                f("steps.first"),
                format!("must equal stages ({}), got {}", b.stages, s.first),
            ));
        }
        if s.refresh != b.stages - b.entry_stage {
            return Err(ProfileError::new(
                f("steps.refresh"),
                format!("must equal stages − entry_stage ({}), got {}", b.stages - b.entry_stage, s.refresh),
            ));
        }
        if s.prefix + s.rebound != s.refresh {
            return Err(ProfileError::new(
                f("steps.rebound"),
                format!("prefix + rebound must equal refresh ({}), got {} + {}", s.refresh, s.prefix, s.rebound),
            ));
        }
        if s.prefix > 0 {
            // A prefix can only run where the condition of the branch is known before the real
            // observation: every earlier branch must finish inside the prefix.
            if let Some(earlier) = self.branch[..index].iter().find(|e| e.steps.rebound > 0) {
                return Err(ProfileError::new(
                    f("steps.prefix"),
                    format!("must be 0: the earlier branch `{}` does not finish inside the prefix", earlier.name),
                ));
            }
        }
        let mut paths = BTreeSet::new();
        for p in &b.rr_paths {
            if !paths.insert(*p) {
                return Err(ProfileError::new(f("rr_paths"), format!("lists `{p}` twice")));
            }
        }
        if b.track.is_empty() {
            return Err(ProfileError::new(f("track"), "needs at least one track"));
        }
        let mut names = BTreeSet::new();
        for t in &b.track {
            if t.name.is_empty() || !names.insert(t.name.as_str()) {
                return Err(ProfileError::new(
                    f("track"),
                    format!("track names must be unique and non-empty, got `{}`", t.name),
                ));
            }
        }
        Ok(())
    }

    /// True if some branch runs anticipatory steps (OR needs one).
    pub fn has_prefix(&self) -> bool {
        self.branch.iter().any(|b| b.steps.prefix > 0)
    }
}

fn finite_at_least(field: &str, v: f64, min: f64) -> PResult<()> {
    if v.is_finite() && v >= min {
        Ok(())
    } else {
        Err(ProfileError::new(field, format!("must be finite and ≥ {min}, got {v}")))
    }
}

fn check_force(field: &str, force: GateForce) -> PResult<()> {
    match force {
        GateForce::Rate(p) if !(0.0..=1.0).contains(&p) => {
            Err(ProfileError::new(field, format!("the rate must be in [0, 1], got {p}")))
        }
        _ => Ok(()),
    }
}

fn parse_value(raw: &str) -> toml::Value {
    match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Writes one `key=value` override into the profile's TOML tree; returns the field it names.
fn set_override(tree: &mut toml::Value, assignment: &str) -> PResult<String> {
    let (key, raw) = assignment
        .split_once('=')
        .ok_or_else(|| ProfileError::new(format!("override `{assignment}`"), "expected key=value"))?;
    let (key, raw) = (key.trim(), raw.trim());
    let field = format!("profile.{key}");
    let assignments = if key == "mode" {
        let mode: Mode = raw.parse().map_err(|e: ProfileError| ProfileError::new(field.clone(), e.message))?;
        let value =
            |v: Result<toml::Value, toml::ser::Error>| v.map_err(|e| ProfileError::new(field.clone(), e.to_string()));
        vec![
            (vec!["mechanisms"], value(toml::Value::try_from(mode.mechanisms()))?),
            (vec!["method"], value(toml::Value::try_from(mode.method()))?),
        ]
    } else {
        vec![(key.split('.').collect(), parse_value(raw))]
    };
    for (path, value) in assignments {
        set_path(tree, &path, value).map_err(|m| ProfileError::new(field.clone(), m))?;
    }
    Ok(field)
}

/// Sets `path` inside `tree`; arrays of tables are addressed by their entries' `name`. Only
/// existing keys can be set (a typo is an error, not a new key). An integer written where the
/// profile holds a float is taken as that float.
fn set_path(tree: &mut toml::Value, path: &[&str], new: toml::Value) -> Result<(), String> {
    let (head, rest) = path.split_first().ok_or("empty key")?;
    match tree {
        toml::Value::Table(table) => {
            if !table.contains_key(*head) {
                let keys: Vec<&str> = table.keys().map(|k| k.as_str()).collect();
                return Err(format!("unknown key `{head}`, expected one of {}", keys.join(", ")));
            }
            let slot = table.get_mut(*head).expect("checked");
            if rest.is_empty() {
                *slot = match (&*slot, new) {
                    (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
                    (_, v) => v,
                };
                Ok(())
            } else {
                set_path(slot, rest, new)
            }
        }
        toml::Value::Array(items) => {
            let names: Vec<String> =
                items.iter().filter_map(|v| v.get("name").and_then(|n| n.as_str()).map(str::to_string)).collect();
            let item = items
                .iter_mut()
                .find(|v| v.get("name").and_then(|n| n.as_str()) == Some(*head))
                .ok_or_else(|| format!("no entry named `{head}`, expected one of {}", names.join(", ")))?;
            if rest.is_empty() {
                Err(format!("`{head}` is an entry; name one of its fields"))
            } else {
                set_path(item, rest, new)
            }
        }
        _ => Err(format!("`{head}`: the parent is not a table")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) const COSMOS_LIKE: &str = r#"
        [rr]
        gamma_cos = 0.984
        gamma_fit = 0.176
        [or]
        tau = 0.12
        kappa_max = 3
        component = [
          { name = "state", weight = 0.5 },
          { name = "primary", weight = 0.3, scale = 255.0 },
          { name = "wrist", weight = 0.2, scale = 255.0 },
        ]
        [[branch]]
        name = "joint"
        split = { q = 2, s = 4, e = 24, L = 28 }
        stages = 5
        entry_stage = 2
        retain_stage = 3
        steps = { first = 5, prefix = 1, rebound = 2, refresh = 3 }
        rr_paths = ["first", "prefix", "refresh"]
        track = [{ name = "joint", remap = true, scope = "4.." }]
    "#;

    fn cosmos_like() -> Profile {
        Profile::from_profile_toml(COSMOS_LIKE).unwrap()
    }

    #[test]
    fn parses_with_defaults() {
        let p = cosmos_like();
        assert_eq!(p.mechanisms, Mechanisms { tr: true, or: true, rr: true });
        assert_eq!((p.rr.alpha_min, p.rr.alpha_max, p.rr.eps), (1.0, 1.25, 1e-8));
        assert_eq!(p.rr.force, GateForce::Natural);
        assert_eq!(p.or.kappa_reset, KappaReset::EveryRefresh);
        assert_eq!(p.or.component[0].scale, 1.0);
        let b = &p.branch[0];
        assert_eq!(b.layer_split().layers_on_reuse(), 8);
        assert_eq!(b.rebind_stage(), 3);
        assert_eq!(b.track[0].scope, SlotRange { start: 4, end: None });
        assert_eq!(b.track[0].shift, 0);
    }

    #[test]
    fn errors_name_the_field() {
        let mut p = cosmos_like();
        let e = p.apply_override("rr.gamma_cos=1.5").unwrap_err();
        assert_eq!(e.to_string(), "profile.rr.gamma_cos: must be in [-1, 1], got 1.5");
        assert_eq!(p, cosmos_like(), "a failed override leaves the profile unchanged");

        let e = p.apply_override("branch.joint.split.q=4").unwrap_err();
        assert_eq!(e.field, "profile.branch[joint].split");
        assert!(e.message.contains("need 0 < q < s < e < L"), "{e}");

        let e = p.apply_override("branch.joint.steps.refresh=4").unwrap_err();
        assert_eq!(e.to_string(), "profile.branch[joint].steps.refresh: must equal stages − entry_stage (3), got 4");

        let e = p.apply_override("branch.joint.retain_stage=1").unwrap_err();
        assert_eq!(e.field, "profile.branch[joint].retain_stage");

        let e = p.apply_override("or.component.wrist.weight=-1").unwrap_err();
        assert_eq!(e.to_string(), "profile.or.component[wrist].weight: must be finite and ≥ 0, got -1");

        let e = p.apply_override("or.force=rate:1.5").unwrap_err();
        assert_eq!(e.to_string(), "profile.or.force: the rate must be in [0, 1], got 1.5");

        let e = p.apply_override("rr.gama_cos=0.5").unwrap_err();
        assert_eq!(e.field, "profile.rr.gama_cos");
        assert!(e.message.contains("unknown key `gama_cos`"), "{e}");

        let e = p.apply_override("branch.video.stages=3").unwrap_err();
        assert!(e.message.contains("no entry named `video`, expected one of joint"), "{e}");

        let e = p.apply_override("or.kappa_max=0").unwrap_err();
        assert_eq!(e.to_string(), "profile.or.kappa_max: must be ≥ 1, got 0");

        let e = Profile::from_profile_toml(&COSMOS_LIKE.replace("gamma_fit = 0.176", "gamma_fit = 0.176\nbogus = 1"))
            .unwrap_err();
        assert!(e.message.contains("unknown field `bogus`"), "{e}");
    }

    #[test]
    fn overrides_every_kind_of_value() {
        let mut p = cosmos_like();
        p.apply_overrides([
            "rr.gamma_cos=0.9",
            "rr.alpha_max=2",
            "rr.force=reject",
            "or.force=rate:0.838",
            "or.tau = 0.2",
            "or.kappa_reset=forced_only",
            "mechanisms.tr=false",
            "branch.joint.split={ q = 1, s = 2, e = 3, L = 4 }",
            "branch.joint.track.joint.scope=1..3",
            "branch.joint.track.joint.shift=1",
            "branch.joint.rr_paths=[\"prefix\"]",
        ])
        .unwrap();
        assert_eq!(p.rr.gamma_cos, 0.9);
        assert_eq!(p.rr.alpha_max, 2.0, "integer coerced to the float field");
        assert_eq!(p.rr.force, GateForce::AlwaysReject);
        assert_eq!(p.or.force, GateForce::Rate(0.838));
        assert_eq!(p.or.tau, 0.2);
        assert_eq!(p.or.kappa_reset, KappaReset::ForcedOnly);
        assert!(!p.mechanisms.tr);
        assert_eq!(p.branch[0].layer_split().range(wamachine_core::Segment::Middle), 2..3);
        assert_eq!(p.branch[0].track[0].scope, SlotRange { start: 1, end: Some(3) });
        assert_eq!(p.branch[0].track[0].shift, 1);
        assert_eq!(p.branch[0].rr_paths, vec![PathKind::Prefix]);
        p.apply_override("mode=no_or").unwrap();
        assert_eq!(p.mechanisms, Mechanisms { tr: true, or: false, rr: true });
        p.apply_override("mode=native").unwrap();
        assert_eq!(p.mechanisms, Mechanisms { tr: false, or: false, rr: false });
        assert!(p.apply_override("mode=fast").is_err());
    }

    #[test]
    fn overrides_that_must_agree_change_together() {
        let mut p = cosmos_like();
        let alone = p.apply_override("branch.joint.entry_stage=3").unwrap_err();
        assert!(alone.field.contains("steps"), "{alone}");
        assert_eq!(p, cosmos_like(), "a rejected override leaves the profile unchanged");
        p.apply_overrides([
            "branch.joint.entry_stage=3",
            "branch.joint.steps={ first = 5, prefix = 1, rebound = 1, refresh = 2 }",
            "mode=no_rr",
        ])
        .unwrap();
        assert_eq!(p.branch[0].entry_stage, 3);
        assert_eq!(p.branch[0].steps.refresh, 2);
        assert_eq!(p.mechanisms, Mechanisms { tr: true, or: true, rr: false });
    }

    #[test]
    fn slot_ranges_and_forces_parse() {
        assert_eq!("4..9".parse::<SlotRange>().unwrap().resolve(9).unwrap(), 4..9);
        assert_eq!("1..".parse::<SlotRange>().unwrap().resolve(3).unwrap(), 1..3);
        assert_eq!("..".parse::<SlotRange>().unwrap().resolve(16).unwrap(), 0..16);
        assert!("4..9".parse::<SlotRange>().unwrap().resolve(5).is_err());
        assert!("3..3".parse::<SlotRange>().is_err());
        assert!("7".parse::<SlotRange>().is_err());
        assert_eq!("rate:0.5".parse::<GateForce>().unwrap(), GateForce::Rate(0.5));
        assert!("sometimes".parse::<GateForce>().is_err());
        for s in ["natural", "accept", "reject", "rate:0.25"] {
            assert_eq!(s.parse::<GateForce>().unwrap().to_string(), s);
        }
    }

    #[test]
    fn prefix_needs_finished_earlier_branches() {
        let two = format!(
            "{COSMOS_LIKE}\n{}",
            r#"
            [[branch]]
            name = "action"
            split = { q = 2, s = 4, e = 24, L = 28 }
            stages = 5
            entry_stage = 2
            retain_stage = 2
            steps = { first = 5, prefix = 1, rebound = 2, refresh = 3 }
            rr_paths = []
            track = [{ name = "action", remap = true }]
            "#
        );
        let e = Profile::from_profile_toml(&two).unwrap_err();
        assert_eq!(e.field, "profile.branch[action].steps.prefix");
    }
}
