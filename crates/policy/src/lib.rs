//! wamachine-policy: `observation → action chunk` for Cosmos Policy, Fast-WAM-IDM and Motus with
//! no Python — camera frames, robot state and an instruction in, executable actions out, with
//! the stateful runtime (native or WAMachine per the profile) inside.
//!
//! Per replan ([`Policy::act`]), as `docs/DESIGN.md` "data flow of a replan":
//! 1. **preprocess** (host, deterministic f32): per-model image ops ([`image::Image`]: flips,
//!    antialiased bilinear resize, crops, tiling / letterbox padding, value scaling) and the
//!    state normalization with the checkpoint's dataset statistics ([`stats::DatasetStats`]);
//! 2. **encode** (inside the engine's `condition`): Wan VAE encode (+ Qwen3-VL for Motus), the
//!    text embedding of the episode's instruction (computed once per instruction in
//!    [`Policy::reset`] and cached);
//! 3. **DiT** via [`wamachine_stateful::Engine`] (first replan / refresh / accepted prefix);
//! 4. **decode**: action readout and un-normalization;
//!
//! and, while the actions execute ([`Policy::anticipate`]; inline, or on a worker thread with
//! [`WamPolicy::with_execution`]`(Execution::Concurrent)`), the anticipatory prefix under the
//! model's prediction: the VAE-decoded predicted frames (ψ), as each spec describes.
//!
//! Every `act` returns the O2A breakdown ([`O2a`]: preprocess / encode / DiT / decode / other),
//! measured on the host clock from the raw observation to the decoded action on the host
//! (devices synchronized around each stage).
//!
//! Per-model facts and the choices made where a spec is silent are documented in [`cosmos`],
//! [`fastwam`] and [`motus`]; [`tiny`] builds all three with seeded random weights, at test
//! size or at full size ([`tiny::Build::full`], e.g. for the GPU O2A breakdown).
//!
//! # Usage
//! ```no_run
//! use wamachine_policy::{tiny, Image, Policy, RawObservation};
//! use wamachine_stateful::Mode;
//!
//! # fn main() -> Result<(), wamachine_policy::PolicyError> {
//! let mut policy = tiny::cosmos(7, Mode::Stateful)?;
//! policy.reset("pick up the black bowl")?; // T5 runs once for this instruction
//! for step in 0..3 {
//!     let frame = Image::filled(40, 40, 3, 128.0); // an 8-bit RGB render (tiny: 40×40)
//!     let obs = RawObservation::new(vec![0.1; 9]).with_camera("primary", frame.clone()).with_camera("wrist", frame);
//!     let chunk = policy.act(&obs)?; // [16, 7] executable actions
//!     println!("replan {step}: {:?}, O2A {:.1} ms", chunk.row(0), chunk.timing.o2a_ms);
//!     policy.anticipate()?; // while the chunk executes
//! }
//! # Ok(()) }
//! ```
//!
//! Full size from the released files (Cosmos; Fast-WAM and Motus are wired the same way with
//! [`fastwam::FastWamKit`] and [`motus::MotusKit`]):
//! ```no_run
//! use candle_core::{DType, Device};
//! use wamachine_cosmos::{Config, CosmosDit, Denoiser};
//! use wamachine_policy::{cosmos::{CosmosKit, Preprocess}, DatasetStats, Policy, WamPolicy};
//! use wamachine_stateful::{Mode, Profile};
//! use wamachine_text::{t5_11b, T5Encoder, TextTokenizer, TokenizerConfig};
//! use wamachine_vae::WanVae;
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let (dev, dt) = (Device::new_cuda(0)?, DType::BF16);
//! let dit = CosmosDit::load(&Config::libero_2b(), "Cosmos-Policy-LIBERO-Predict2-2B.pt", dt, &dev)?;
//! let vae = WanVae::load(&wamachine_vae::Config::wan21(), "tokenizer.pth", dt, &dev)?;
//! let tokenizer = TextTokenizer::from_file("t5-11b/tokenizer.json", TokenizerConfig::cosmos())?;
//! let t5 = T5Encoder::load(&t5_11b(), "t5-11b/model.safetensors", dt, &dev)?;
//! let stats = DatasetStats::from_file("libero_dataset_statistics.json")?;
//! let kit = CosmosKit::new(Denoiser::new(dit), vae, tokenizer, t5, Preprocess::libero(), &stats)?;
//! let mut policy = WamPolicy::new(kit, Profile::for_model("models", "cosmos")?, 195).with_mode(Mode::Stateful);
//! policy.reset("put both the alphabet soup and the tomato sauce in the basket")?;
//! # Ok(()) }
//! ```

pub mod cosmos;
pub mod error;
pub mod fastwam;
pub mod image;
pub mod motus;
pub mod observation;
pub mod pixels;
pub mod policy;
pub mod stats;
pub mod tiny;

pub use error::{PolicyError, Result};
pub use image::Image;
pub use observation::RawObservation;
pub use pixels::{Pipeline, PixelModel, StageTimes};
pub use policy::{
    wall_clock, ActionChunk, Anticipation, ClockFactory, CountingEncoder, Kit, O2a, Policy, TextStage, WamPolicy,
};
pub use stats::{check_state, DatasetStats, Range};
pub use wamachine_stateful::{Execution, Mode};
