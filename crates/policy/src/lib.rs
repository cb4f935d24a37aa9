//! wamachine-policy: the road from a robot's observation to its actions for Cosmos Policy,
//! Fast-WAM-IDM and Motus, with no Python — camera frames, robot state and an instruction in,
//! executable actions out, the stateful runtime (native or WAMachine per the profile) inside.
//!
//! ```text
//! RawObservation (named RGB frames + robot state)      instruction
//!    │ Adapter::preprocess (host pixel ops, state norm.)  │ InstructionEncoder (once per instruction)
//!    ▼                                                    ▼
//! Observation (model-input tensors) ──► Policy::act ──► stateful::Engine::replan
//!    Adapter::condition: VAE / DCT encode (+ Qwen3-VL for Motus) + the bound text → Condition
//!    per denoising step: embed ─► blocks[head, probe] ─► RR gate ─► blocks[middle] or reuse
//!                        ─► blocks[tail] ─► output ─► solver step
//!    Adapter::readout: latent → actions, un-normalized
//!    ▼
//! PolicyOutput { ActionChunk, O2a, ReplanRecord }
//!    while the chunk executes: Policy::anticipate → the prefix under ψ (Adapter::forecast)
//! ```
//!
//! - [`Adapter`] (one per model: [`CosmosAdapter`], [`FastWamAdapter`], [`MotusAdapter`]): the
//!   model's forward, condition and readout on the engine's contract, and its preprocessing.
//!   Without encoders an adapter takes model-input latents: the entry point of the golden-config
//!   tests.
//! - [`Policy`] / [`WamPolicy`]: the closed-loop API over the engine (sync or concurrent
//!   prefix), with the O2A breakdown of every replan ([`O2a`]).
//! - [`build`]: one builder per model (small / tiny / full configs, seeded-random or checkpoint
//!   weights, encoders, statistics, the fitted profile).
//! - [`Environment`] / [`run_episode`]: closed-loop episodes on the road; [`SyntheticScene`]
//!   is a synthetic environment for any model.
//! - [`dct`]: the block-DCT pixel code of the models trained on the reacher task, and
//!   [`latent_vlm`], what stands in for Qwen3-VL on Motus's DCT road.
//! - [`calibrate`]: BAC\'s update schedules calibrated on an environment\'s episodes.
//!
//! Per-model facts and the choices made where a spec is silent are documented in [`cosmos`],
//! [`fastwam`] and [`motus`].
//!
//! # Usage
//! ```no_run
//! use wamachine_policy::build::{self, BuildOptions, Size};
//! use wamachine_policy::{Image, Policy, RawObservation};
//!
//! # fn main() -> Result<(), wamachine_policy::PolicyError> {
//! let mut policy = build::cosmos(&BuildOptions::cpu(Size::Small, 7))?.policy;
//! policy.reset("pick up the black bowl")?; // T5 runs once for this instruction
//! for step in 0..3 {
//!     let frame = Image::filled(40, 40, 3, 128.0); // an 8-bit RGB render (small size: 40×40)
//!     let obs = RawObservation::new(vec![0.1; 9]).with_camera("primary", frame.clone()).with_camera("wrist", frame);
//!     let out = policy.act(&obs)?; // [16, 7] executable actions
//!     println!("replan {step}: {:?}, O2A {:.1} ms", out.actions.row(0), out.timing.o2a_ms);
//!     policy.anticipate(None)?; // while the chunk executes
//! }
//! # Ok(()) }
//! ```

pub mod adapter;
pub mod build;
pub mod calibrate;
pub mod cosmos;
pub mod dct;
pub mod episode;
pub mod error;
pub mod fastwam;
pub mod image;
pub mod latent_vlm;
pub mod motus;
pub mod observation;
pub mod policy;
pub mod stats;
pub mod synthetic;
pub mod text;

pub use adapter::{Adapter, Camera, RawInputs};
pub use cosmos::{CosmosAdapter, CosmosEncoder};
pub use episode::{run_episode, EnvStep, Environment, EpisodeStart};
pub use error::{PolicyError, Result};
pub use fastwam::{FastWamAdapter, FastWamCode, FastWamEncoder};
pub use image::Image;
pub use latent_vlm::LatentVlm;
pub use motus::{MotusAdapter, MotusCode, MotusDct, MotusEncoders};
pub use observation::RawObservation;
pub use policy::{wall_clock, ClockFactory, O2a, Policy, PolicyOutput, WamPolicy};
pub use stats::{check_state, DatasetStats, Range};
pub use synthetic::SyntheticScene;
pub use text::{InstructionEncoder, TextStage};
pub use wamachine_stateful::{ActionChunk, Execution, Mode};
