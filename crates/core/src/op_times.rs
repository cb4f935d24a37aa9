//! Op-level GPU time breakdown: the `nn` functions (and the models' linears) open a [`scope`]
//! of an [`Op`] class; while a [`Session`] is active on this thread, each outermost scope on a
//! CUDA tensor records a pair of CUDA events on the device's stream, and [`Session::finish`]
//! sums their elapsed times per class.
//!
//! Event time between two points on the stream is kernel time only when the GPU is never idle
//! in between: in a host-bound eager forward it also counts the launch gaps. The profiling
//! binary therefore queues a spin kernel (`wamachine_core::cuda::spin`) ahead of the forward, so
//! the host enqueues the whole forward before the GPU reaches it ("device-bound" replay).
//! Off the GPU, or with no session, a scope costs one thread-local check.

use std::collections::BTreeMap;

use candle_core::Tensor;

/// Classes of the breakdown.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Op {
    /// Attention core: QKᵀ, softmax, PV (fused or not).
    Attention,
    /// Linear layers (GEMM, + bias / activation).
    Linear,
    /// LayerNorm / RMSNorm (fused with the modulation where the model calls the fused form).
    Norm,
    /// AdaLN modulation `x·(1 + scale) + shift` on its own.
    Modulate,
    /// Gated residual `h + g·y`.
    Residual,
    /// Rotary embedding.
    Rope,
    /// Head split / merge copies.
    Layout,
}

impl Op {
    pub fn name(self) -> &'static str {
        match self {
            Op::Attention => "attention",
            Op::Linear => "linear",
            Op::Norm => "norm",
            Op::Modulate => "modulate",
            Op::Residual => "residual",
            Op::Rope => "rope",
            Op::Layout => "layout",
        }
    }
}

/// Per-class totals of one session: (calls, milliseconds).
#[derive(Clone, Debug, Default)]
pub struct OpTimes {
    pub per_op: BTreeMap<Op, (usize, f64)>,
}

impl OpTimes {
    pub fn total_ms(&self) -> f64 {
        self.per_op.values().map(|v| v.1).sum()
    }

    pub fn calls(&self) -> usize {
        self.per_op.values().map(|v| v.0).sum()
    }

    /// Adds another session's totals (e.g. several forwards of one replan).
    pub fn add(&mut self, other: &OpTimes) {
        for (op, (n, ms)) in &other.per_op {
            let e = self.per_op.entry(*op).or_default();
            e.0 += n;
            e.1 += ms;
        }
    }
}

#[cfg(feature = "cuda")]
mod imp {
    use super::{Op, OpTimes};
    use candle_core::cuda_backend::cudarc::driver::{sys, CudaEvent, CudaStream};
    use candle_core::{Device, Result, Tensor};
    use std::cell::RefCell;
    use std::sync::Arc;

    struct State {
        stream: Arc<CudaStream>,
        on: bool,
        pool: Vec<CudaEvent>,
        spans: Vec<(Op, CudaEvent, CudaEvent)>,
        depth: usize,
    }

    impl State {
        fn record(&mut self) -> Option<CudaEvent> {
            let ev = match self.pool.pop() {
                Some(e) => e,
                None => self.stream.context().new_event(Some(sys::CUevent_flags::CU_EVENT_DEFAULT)).ok()?,
            };
            ev.record(&self.stream).ok()?;
            Some(ev)
        }
    }

    thread_local! {
        static STATE: RefCell<Option<State>> = const { RefCell::new(None) };
    }

    pub struct Scope {
        open: Option<(Op, CudaEvent)>,
        counted: bool,
    }

    pub fn scope(op: Op, x: &Tensor) -> Scope {
        if !x.device().is_cuda() {
            return Scope { open: None, counted: false };
        }
        STATE.with(|cell| {
            let mut g = cell.borrow_mut();
            let Some(s) = g.as_mut().filter(|s| s.on) else { return Scope { open: None, counted: false } };
            s.depth += 1;
            if s.depth > 1 {
                return Scope { open: None, counted: true };
            }
            Scope { open: s.record().map(|e| (op, e)), counted: true }
        })
    }

    impl Drop for Scope {
        fn drop(&mut self) {
            if !self.counted {
                return;
            }
            STATE.with(|cell| {
                let mut g = cell.borrow_mut();
                let Some(s) = g.as_mut() else { return };
                s.depth = s.depth.saturating_sub(1);
                if let Some((op, start)) = self.open.take() {
                    match s.record() {
                        Some(end) => s.spans.push((op, start, end)),
                        None => s.pool.push(start),
                    }
                }
            });
        }
    }

    pub fn start(device: &Device) -> Result<()> {
        let Device::Cuda(d) = device else { return Ok(()) };
        let stream = d.cuda_stream();
        STATE.with(|cell| {
            let mut g = cell.borrow_mut();
            match g.as_mut() {
                Some(s) if Arc::ptr_eq(&s.stream, &stream) => {
                    s.on = true;
                    s.depth = 0;
                    let spans = std::mem::take(&mut s.spans);
                    for (_, a, b) in spans {
                        s.pool.push(a);
                        s.pool.push(b);
                    }
                }
                _ => *g = Some(State { stream, on: true, pool: Vec::new(), spans: Vec::new(), depth: 0 }),
            }
        });
        Ok(())
    }

    pub fn finish() -> Result<OpTimes> {
        let spans = STATE.with(|cell| {
            cell.borrow_mut().as_mut().map(|s| {
                s.on = false;
                std::mem::take(&mut s.spans)
            })
        });
        let mut out = OpTimes::default();
        let Some(spans) = spans else { return Ok(out) };
        let err = |e| candle_core::Error::Cuda(Box::new(e));
        let mut recycled = Vec::with_capacity(spans.len() * 2);
        for (op, a, b) in spans {
            b.synchronize().map_err(err)?;
            let ms = a.elapsed_ms(&b).map_err(err)? as f64;
            let e = out.per_op.entry(op).or_default();
            e.0 += 1;
            e.1 += ms;
            recycled.push(a);
            recycled.push(b);
        }
        STATE.with(|cell| {
            if let Some(s) = cell.borrow_mut().as_mut() {
                s.pool.extend(recycled);
            }
        });
        Ok(out)
    }
}

#[cfg(not(feature = "cuda"))]
mod imp {
    use super::{Op, OpTimes};
    use candle_core::{Device, Result, Tensor};

    pub struct Scope;

    pub fn scope(_: Op, _: &Tensor) -> Scope {
        Scope
    }

    pub fn start(_: &Device) -> Result<()> {
        Ok(())
    }

    pub fn finish() -> Result<OpTimes> {
        Ok(OpTimes::default())
    }
}

/// A guard timing the enclosed work as `op` (outermost scope only) while a session is active.
pub use imp::Scope;

/// Opens a scope of class `op` for work on `x`'s device.
#[inline]
pub fn scope(op: Op, x: &Tensor) -> Scope {
    imp::scope(op, x)
}

/// Starts a profiling session on this thread for `device` (no-op off CUDA).
pub fn start(device: &candle_core::Device) -> candle_core::Result<()> {
    imp::start(device)
}

/// Ends the session: synchronizes and returns the per-class totals.
pub fn finish() -> candle_core::Result<OpTimes> {
    imp::finish()
}
