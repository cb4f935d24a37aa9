//! wamachine-solver: the samplers of the three World Action Models, written so a trajectory can
//! start at any stage from a given latent and be paused and resumed with its full history.
//! Model-agnostic: the model crates supply the model call and the post-step hook.
//!
//! # Stage vocabulary (wamachine-profiles.md, cosmos-policy.md §5.1)
//! Stage k is the k-th model call of a full trajectory, k = 0..n−1. The state at stage k
//! ([`SolverState`]) is the latent that *enters* call k, at noise level σ_k
//! ([`Schedule::sigma`]), plus the solver history; `step` consumes the model output of call k
//! and returns the state at stage k+1. The state at stage n is finished and its latent is the
//! sample. The stateful runtime enters at stage b0 with `start(x̄ + σ_b0·d, b0)` (no history),
//! retains the state at stage r (a clone), and continues it with `resume`.
//!
//! # Equations
//! - Cosmos Policy ([`ResMultistep`], §5): Karras `σ_i = (σ_max^{1/ρ} + i/(n−1)·(σ_min^{1/ρ} −
//!   σ_max^{1/ρ}))^ρ` (80, 4, 7, n = 5), model output x0, float64 state. Without history
//!   `x_{k+1} = ((σ_k − σ_{k+1})/σ_k)·x0_k + (σ_{k+1}/σ_k)·x_k`; with the previous x0 (RES 2ab)
//!   `x_{k+1} = e^{−h}·x_k + h·(b1·x0_k + b2·x0_{k−1})` ([`SecondOrder`]); the last call at σ_min
//!   is the clean call whose x0 is the sample. Model time input `t = σ/(1+σ)`.
//! - Fast-WAM (§5) and Motus (§7) ([`FlowEuler`]): `σ_k = s·u_k/(1 + (s−1)·u_k)`,
//!   `u = linspace(1, 0, N+1)` (s = 5 for Fast-WAM, 1 for Motus, N = 10), model output the
//!   velocity, `x_{k+1} = x_k + (σ_{k+1} − σ_k)·v̂`, model time input `t_k = 1000·σ_k`; the
//!   video branch resets latent frame 0 to the observation after every update ([`PostStep`]).
//!
//! Schedules come in the goldens' float32 arithmetic or the official bf16 roundings
//! ([`SchedulePrecision`]).
//!
//! # Driving a trajectory
//! ```
//! use candle_core::{Device, Tensor};
//! use wamachine_solver::{FlowConfig, FlowEuler, SeededNoise, Solver};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let solver = FlowEuler::new(FlowConfig::fastwam())?;
//! let eps = SeededNoise::new(42).standard_normal((1, 8, 7), &Device::Cpu)?;
//! let model = |x: &Tensor, t: f64| x.affine(1e-3 * t, 0.0); // stands in for the DiT
//! let mut state = solver.start(&eps, 0)?;
//! while !solver.is_done(&state) {
//!     let t = solver.schedule().time_input(state.stage())?;
//!     let v = model(&solver.model_input(&state)?, t)?;
//!     state = solver.step(&state, &v)?;
//! }
//! let actions = solver.sample(&state)?;
//! assert_eq!(actions.dims(), &[1, 8, 7]);
//! # Ok(()) }
//! ```

mod error;
mod euler;
mod noise;
mod prediction;
mod res;
mod schedule;
mod state;

use candle_core::Tensor;

pub use error::{Result, SolverError};
pub use euler::FlowEuler;
pub use noise::SeededNoise;
pub use prediction::Prediction;
pub use res::{FirstOrder, ResMultistep, SecondOrder};
pub use schedule::{torch_linspace, FlowConfig, KarrasConfig, Schedule, SchedulePrecision};
pub use state::{History, PostStep, SolverState};

/// A sampler over a fixed [`Schedule`]; the state is a value handed in and returned.
/// Every method validates its input and returns a [`SolverError`] instead of panicking.
pub trait Solver: Send + Sync {
    /// σ per stage (plus σ_n = 0) and the model time inputs.
    fn schedule(&self) -> &Schedule;

    /// What the model output predicts and how the latent mixes sample and noise.
    fn prediction(&self) -> Prediction;

    /// A state entering `stage` (0 ≤ stage < n) with no history: fresh noise `σ_stage·ε`, or a
    /// remapped latent. The post-step hook is applied to it. The latent is converted to the
    /// state dtype (float64 for RES; kept as given for flow Euler).
    fn start(&self, latent: &Tensor, stage: usize) -> Result<SolverState>;

    /// Continues a retained state (stage ≤ n) exactly where it stopped, history included, after
    /// checking that this solver can continue it; the post-step hook is applied to its latent
    /// (identity under the hook it was produced with; a rebound observation takes effect here).
    fn resume(&self, retained: SolverState) -> Result<SolverState>;

    /// The tensor to feed the model at the state's stage (float32 view for RES).
    fn model_input(&self, state: &SolverState) -> Result<Tensor>;

    /// One update with the model output of the state's stage; then the post-step hook runs on
    /// the latent entering the next stage. Errors on a finished state, a shape mismatch, and
    /// (with the finite check on, the default) a non-finite model output.
    fn step(&self, state: &SolverState, model_output: &Tensor) -> Result<SolverState>;

    /// Whether the state has passed the last stage.
    fn is_done(&self, state: &SolverState) -> bool {
        state.stage() >= self.schedule().num_stages()
    }

    /// The sample of a finished state, in the state dtype (RES: the clean call's x0 as float64;
    /// its float32 cast is the official output bit for bit).
    fn sample(&self, state: &SolverState) -> Result<Tensor> {
        let num_stages = self.schedule().num_stages();
        if self.is_done(state) {
            Ok(state.latent().clone())
        } else {
            Err(SolverError::NotFinished { stage: state.stage(), num_stages })
        }
    }
}
