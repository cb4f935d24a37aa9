//! wamachine-qwen3vl: Qwen3-VL-2B-Instruct as Motus's vision-language encoder — the final-norm
//! hidden states of the language model over an instruction + image prompt (motus.md §2.4, §3;
//! encoders.md §2).
//!
//! Forked from candle-transformers' `qwen3_vl` where it differs from Hugging Face: interleaved
//! M-RoPE from 3-D position ids ([`RopeIndex`], [`MRope`]), a causal prefill mask, DeepStack
//! injection, and hidden states of every position. The vision tower follows HF numerics (exact
//! GELU in the mergers, torch's linspace in the position resampling, rotary in f32); candle's
//! vision types are private, so it is rebuilt here with the same key tree.
//!
//! - [`Qwen3VL`]: `forward(&Inputs) → [B, L, hidden]`, `forward_tapped` for intermediates.
//! - [`Processor`]: `tokenizer.json` + [`ImageProcessor`] → [`Inputs`] in Motus's prompt layout.
//! - [`load`] / [`load_from`]: strict loading of HF-named weights.
//! - [`verify`]: every row of `tests/golden/qwen3vl`.
//!
//! Precision: the f32 path is the reference. In bf16 the statistics of LayerNorm/RMSNorm, the
//! softmax, the vision rotary (applied to f32 q/k, as HF) and the rotary tables (f32, then cast
//! like HF) stay f32; the rest runs in the weights' dtype.
//!
//! ```no_run
//! # fn demo(image: wamachine_qwen3vl::RgbImage) -> Result<(), Box<dyn std::error::Error>> {
//! use candle_core::{DType, Device};
//! use wamachine_qwen3vl::{load, Config, ImageProcessor, Processor};
//!
//! let cfg = Config::qwen3_vl_2b();
//! let device = Device::new_cuda(0)?;
//! let model = load(&cfg, "Qwen/Qwen3-VL-2B-Instruct/model.safetensors", DType::BF16, &device)?;
//! let processor = Processor::from_hf_cache("Qwen/Qwen3-VL-2B-Instruct", ImageProcessor::qwen3_vl(), &cfg)?;
//! let inputs = processor.motus_prompt("The whole scene is … task: stack the cups", &image, &device)?;
//! let hidden = model.forward(&inputs)?; // [1, L_u, 2048]
//! # Ok(()) }
//! ```

pub mod config;
pub mod load;
pub mod model;
pub mod position;
pub mod processor;
pub mod tap;
pub mod text;
pub mod verify;
pub mod vision;

pub use config::{Config, ConfigError, InvFreq, TextConfig, VisionConfig};
pub use load::{key_map, load, load_from, LM_HEAD_SKIP};
pub use model::{Inputs, Qwen3VL};
pub use position::{Grid, InputError, MRope, RopeIndex};
pub use processor::{text_then_image_turn, ImageProcessor, Normalize, Processor, ProcessorError, RgbImage};
pub use tap::{Probe, Tap};
pub use verify::{verify, verify_on};
