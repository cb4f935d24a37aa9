//! The DiT clock of a device: wall-clock spans on the CPU (the engine's default, exact there:
//! candle's CPU calls are synchronous), CUDA events on the model's stream on a GPU.
//!
//! On a GPU the clock also counts the CUDA driver calls made inside its spans (host↔device
//! copies, synchronizations, kernel launches) when the driver-call interposer
//! `benches/gpu/copycount.c` is preloaded: the "no host↔device copies inside the denoising loop"
//! check of issue 9.

#[cfg(feature = "cuda")]
use std::sync::{Arc, Mutex};

use anyhow::Result;
use candle_core::Device;
use wamachine_stateful::{Engine, WamModel};

/// Driver calls inside the DiT spans since the last [`SpanCopies::take`].
#[derive(Clone, Default)]
pub struct SpanCopies {
    #[cfg(feature = "cuda")]
    inner: Arc<Mutex<wamachine_core::cuda::CopyCounts>>,
}

impl SpanCopies {
    /// The counts since the last take, `None` without the interposer (or on a CPU build).
    #[cfg(feature = "cuda")]
    pub fn take(&self) -> Option<wamachine_core::cuda::CopyCounts> {
        wamachine_core::cuda::copy_counts()?;
        Some(std::mem::take(&mut *self.inner.lock().expect("span copy counter")))
    }
}

/// Gives the engine the clock of `device`; on a GPU also the counter of the driver calls
/// inside the clock's spans.
#[cfg(feature = "cuda")]
pub fn attach<M: WamModel>(engine: Engine<M>, device: &Device) -> Result<(Engine<M>, Option<SpanCopies>)> {
    use wamachine_core::cuda::{copy_counts, CopyCounts, EventClock};

    /// `wamachine_core::cuda::EventClock` as the engine's `DitClock`, counting driver calls
    /// between `begin` and `end`; with `WAMACHINE_SPAN_MARKERS=1` it also enqueues the span
    /// marker kernels just outside each span (for a kernel trace; they add no time to a span).
    struct CudaClock {
        events: EventClock,
        copies: SpanCopies,
        open: Option<CopyCounts>,
        markers: Option<(Device, bool)>,
    }

    impl CudaClock {
        /// Marks a span boundary once per span (a failed marker only loses it in the trace).
        fn mark(&mut self, begin: bool) {
            if let Some((device, open)) = &mut self.markers {
                if *open != begin {
                    let _ = wamachine_core::cuda::span_marker(device, begin);
                    *open = begin;
                }
            }
        }
    }

    impl wamachine_stateful::DitClock for CudaClock {
        fn begin(&mut self) {
            self.mark(true);
            self.events.begin();
            if self.open.is_none() {
                self.open = copy_counts();
            }
        }
        fn end(&mut self) {
            self.events.end();
            self.mark(false);
            if let (Some(start), Some(now)) = (self.open.take(), copy_counts()) {
                self.copies.inner.lock().expect("span copy counter").add(&now.since(&start));
            }
        }
        fn take_ms(&mut self) -> f64 {
            self.events.take_ms()
        }
    }

    if device.is_cuda() {
        let copies = SpanCopies::default();
        let markers = (std::env::var("WAMACHINE_SPAN_MARKERS").as_deref() == Ok("1")).then(|| (device.clone(), false));
        let clock = CudaClock { events: EventClock::new(device)?, copies: copies.clone(), open: None, markers };
        Ok((engine.with_clock(Box::new(clock)), Some(copies)))
    } else {
        Ok((engine, None))
    }
}

/// Gives the engine the clock of `device` (a CPU-only build: the default wall clock).
#[cfg(not(feature = "cuda"))]
pub fn attach<M: WamModel>(engine: Engine<M>, _device: &Device) -> Result<(Engine<M>, Option<SpanCopies>)> {
    Ok((engine, None))
}

/// What the clock measures, for the output.
pub fn describe(device: &Device) -> &'static str {
    if device.is_cuda() {
        "CUDA-event time of the DiT spans"
    } else {
        "wall time of the DiT spans (CPU calls are synchronous)"
    }
}
