//! CUDA-only runtime utilities (feature `cuda-runtime`): the CUDA-event DiT timer, GPU memory
//! reporting, CUDA-graph capture of fixed-shape steps, and (feature `cuda`, our kernels) a spin
//! kernel for device-bound timing.

use std::sync::Arc;

use candle_core::cuda_backend::cudarc::driver::{sys, CudaEvent, CudaGraph, CudaStream, DriverError};
use candle_core::{bail, CudaDevice, Device, Result, Tensor};

use crate::layout::dense_order;

fn err(e: DriverError) -> candle_core::Error {
    candle_core::Error::Cuda(Box::new(e))
}

fn check(r: sys::CUresult, what: &str) -> Result<()> {
    if r == sys::CUresult::CUDA_SUCCESS {
        Ok(())
    } else {
        bail!("{what}: {r:?}")
    }
}

/// The CUDA device behind `device`.
pub fn cuda_device(device: &Device) -> Result<&CudaDevice> {
    match device {
        Device::Cuda(d) => Ok(d),
        _ => bail!("not a CUDA device: {device:?}"),
    }
}

/// Enqueues a kernel that keeps the GPU busy for `ms` milliseconds, then returns at once.
/// Queued before a region, it lets the host enqueue the whole region before the GPU reaches it,
/// so events time the kernels without launch gaps.
#[cfg(feature = "cuda")]
pub fn spin(device: &Device, ms: f64) -> Result<()> {
    crate::nn::cuda_kernels::spin(device, (ms * 1e6) as u64)
}

/// Enqueues an empty kernel named `dit_span_begin` (`begin`) or `dit_span_end`, so that a
/// kernel trace (benches/gpu/kernelprof.c) shows where the DiT spans are.
#[cfg(feature = "cuda")]
pub fn span_marker(device: &Device, begin: bool) -> Result<()> {
    crate::nn::cuda_kernels::span_marker(device, begin)
}

// ------------------------------------------------------------------ small-upload cache

/// While alive (on this thread), candle serves its small host→device uploads — the dims and
/// strides of every broadcast / strided op, small `Tensor::new`s — from a content-keyed cache of
/// device copies (`enable_cuda_graph_htod_cache`) instead of a pageable `cuMemcpyHtoDAsync`,
/// which waits for the stream to drain before it copies. Required for CUDA-graph capture; in
/// eager mode it removes those per-op host/GPU serialization points. Entries (≤ 4 KiB each,
/// one per distinct content) live for the process.
pub struct ParamCache {
    _guard: Box<dyn std::any::Any>,
}

thread_local! {
    /// Live [`ParamCache`] guards of this thread (candle keeps its own count private).
    static PARAM_CACHE_DEPTH: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Turns the small-upload cache on for this thread until the returned guard is dropped.
pub fn param_cache(device: &Device) -> Result<ParamCache> {
    let guard = Box::new(cuda_device(device)?.enable_cuda_graph_htod_cache());
    PARAM_CACHE_DEPTH.with(|d| d.set(d.get() + 1));
    Ok(ParamCache { _guard: guard })
}

impl Drop for ParamCache {
    fn drop(&mut self) {
        PARAM_CACHE_DEPTH.with(|d| d.set(d.get().saturating_sub(1)));
    }
}

/// Whether a [`ParamCache`] is alive on this thread.
pub fn param_cache_active() -> bool {
    PARAM_CACHE_DEPTH.with(|d| d.get() > 0)
}

// ------------------------------------------------------------------ DiT clock

/// GPU time of the spans bracketed by [`EventClock::begin`] / [`EventClock::end`]: a pair of
/// CUDA events recorded on the device's stream (no synchronization inside the loop);
/// [`EventClock::take_spans_ms`] waits for the last event and returns the elapsed time of each
/// span since the previous take, in order ([`EventClock::take_ms`]: their sum). The method set
/// of `wamachine_stateful::DitClock`; the runtime wraps it in a newtype implementing that trait
/// (keying the spans it opens). Events are recycled. A failed event record never panics: the
/// span is lost and the next take reports the error.
pub struct EventClock {
    stream: Arc<CudaStream>,
    open: Option<CudaEvent>,
    spans: Vec<(CudaEvent, CudaEvent)>,
    pool: Vec<CudaEvent>,
    failed: Option<String>,
}

impl EventClock {
    /// A clock on `device`'s stream (the stream candle launches on).
    pub fn new(device: &Device) -> Result<Self> {
        Ok(Self::on_stream(cuda_device(device)?.cuda_stream()))
    }

    /// A clock on another stream (e.g. the anticipatory prefix's stream).
    pub fn on_stream(stream: Arc<CudaStream>) -> Self {
        Self { stream, open: None, spans: Vec::new(), pool: Vec::new(), failed: None }
    }

    fn record(&mut self) -> Option<CudaEvent> {
        let ev = match self.pool.pop() {
            Some(e) => e,
            None => match self.stream.context().new_event(Some(sys::CUevent_flags::CU_EVENT_DEFAULT)) {
                Ok(e) => e,
                Err(e) => {
                    self.failed = Some(e.to_string());
                    return None;
                }
            },
        };
        if let Err(e) = ev.record(&self.stream) {
            self.failed = Some(e.to_string());
            return None;
        }
        Some(ev)
    }

    /// Marks the start of a DiT span; `true` if this call opened one (`false`: a span was
    /// already open, or recording failed).
    pub fn begin(&mut self) -> bool {
        if self.open.is_some() {
            return false;
        }
        self.open = self.record();
        self.open.is_some()
    }

    /// Marks the end of the open span; `true` if a span was completed (it is among the next
    /// take's spans).
    pub fn end(&mut self) -> bool {
        let Some(start) = self.open.take() else { return false };
        match self.record() {
            Some(end) => {
                self.spans.push((start, end));
                true
            }
            None => {
                self.pool.push(start);
                false
            }
        }
    }

    /// Spans recorded since the last take.
    pub fn pending(&self) -> usize {
        self.spans.len()
    }

    /// GPU milliseconds of each span since the last take, in the order they were recorded
    /// (synchronizes on each span's end event). The spans are consumed even on an error.
    pub fn try_take_spans_ms(&mut self) -> Result<Vec<f64>> {
        let spans = std::mem::take(&mut self.spans);
        if let Some(e) = self.failed.take() {
            self.pool.extend(spans.into_iter().flat_map(|(a, b)| [a, b]));
            bail!("EventClock: recording an event failed: {e}");
        }
        let mut out = Vec::with_capacity(spans.len());
        for (a, b) in spans {
            b.synchronize().map_err(err)?;
            out.push(a.elapsed_ms(&b).map_err(err)? as f64);
            self.pool.push(a);
            self.pool.push(b);
        }
        Ok(out)
    }

    /// Summed GPU milliseconds of the spans since the last take (synchronizes on the last event).
    pub fn try_take_ms(&mut self) -> Result<f64> {
        Ok(self.try_take_spans_ms()?.iter().fold(0.0, |t, ms| t + ms))
    }

    /// [`EventClock::try_take_spans_ms`], `None` on a CUDA error (the caller reports NaN).
    pub fn take_spans_ms(&mut self) -> Option<Vec<f64>> {
        self.try_take_spans_ms().ok()
    }

    /// [`EventClock::try_take_ms`], NaN on a CUDA error (the trait's signature has no `Result`).
    pub fn take_ms(&mut self) -> f64 {
        self.try_take_ms().unwrap_or(f64::NAN)
    }
}

/// Times `f` with one pair of events on `device`'s stream: `(result, GPU ms)`. Synchronizes.
pub fn time_gpu<T>(device: &Device, f: impl FnOnce() -> Result<T>) -> Result<(T, f64)> {
    let mut clock = EventClock::new(device)?;
    clock.begin();
    let r = f()?;
    clock.end();
    Ok((r, clock.try_take_ms()?))
}

// ------------------------------------------------------------------ memory

/// GPU memory of the device's default memory pool (candle allocates through cudarc's
/// `cuMemAllocAsync`, i.e. from this pool) plus the driver's whole-device view.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MemoryReport {
    /// Bytes allocated from the pool now.
    pub used_bytes: u64,
    /// High-water mark of allocated bytes since the last [`reset_peak_memory`].
    pub peak_used_bytes: u64,
    /// High-water mark of bytes the pool reserved from the device.
    pub peak_reserved_bytes: u64,
    /// `total − free` of `cuMemGetInfo` (every context and allocation on the device).
    pub device_used_bytes: u64,
    pub device_total_bytes: u64,
}

fn default_pool(dev: &CudaDevice) -> Result<sys::CUmemoryPool> {
    let ctx = dev.cuda_stream().context().clone();
    ctx.bind_to_thread().map_err(err)?;
    let mut pool: sys::CUmemoryPool = std::ptr::null_mut();
    check(unsafe { sys::cuDeviceGetDefaultMemPool(&mut pool, ctx.cu_device()) }, "cuDeviceGetDefaultMemPool")?;
    Ok(pool)
}

fn pool_attr(pool: sys::CUmemoryPool, attr: sys::CUmemPool_attribute) -> Result<u64> {
    let mut v: u64 = 0;
    check(unsafe { sys::cuMemPoolGetAttribute(pool, attr, (&mut v as *mut u64).cast()) }, "cuMemPoolGetAttribute")?;
    Ok(v)
}

fn set_pool_attr(pool: sys::CUmemoryPool, attr: sys::CUmemPool_attribute, mut v: u64) -> Result<()> {
    check(unsafe { sys::cuMemPoolSetAttribute(pool, attr, (&mut v as *mut u64).cast()) }, "cuMemPoolSetAttribute")
}

/// The pool's counters and the device's used/total memory.
pub fn memory(device: &Device) -> Result<MemoryReport> {
    use sys::CUmemPool_attribute as A;
    let dev = cuda_device(device)?;
    let pool = default_pool(dev)?;
    let (free, total) = dev.cuda_stream().context().mem_get_info().map_err(err)?;
    Ok(MemoryReport {
        used_bytes: pool_attr(pool, A::CU_MEMPOOL_ATTR_USED_MEM_CURRENT)?,
        peak_used_bytes: pool_attr(pool, A::CU_MEMPOOL_ATTR_USED_MEM_HIGH)?,
        peak_reserved_bytes: pool_attr(pool, A::CU_MEMPOOL_ATTR_RESERVED_MEM_HIGH)?,
        device_used_bytes: (total - free) as u64,
        device_total_bytes: total as u64,
    })
}

/// Resets the pool's high-water marks to the current usage.
pub fn reset_peak_memory(device: &Device) -> Result<()> {
    use sys::CUmemPool_attribute as A;
    let pool = default_pool(cuda_device(device)?)?;
    set_pool_attr(pool, A::CU_MEMPOOL_ATTR_USED_MEM_HIGH, 0)?;
    set_pool_attr(pool, A::CU_MEMPOOL_ATTR_RESERVED_MEM_HIGH, 0)
}

/// Lets the pool keep freed memory across synchronizations (release threshold = ∞) instead of
/// returning it to the device at every sync (the default, threshold 0), so that steady-state
/// allocations are served from the pool — what a caching allocator does.
pub fn keep_pool_memory(device: &Device) -> Result<()> {
    let pool = default_pool(cuda_device(device)?)?;
    set_pool_attr(pool, sys::CUmemPool_attribute::CU_MEMPOOL_ATTR_RELEASE_THRESHOLD, u64::MAX)
}

// ------------------------------------------------------------------ CUDA graphs

/// A captured fixed-shape step (e.g. a DiT forward, or one layer segment of it) replayed as one
/// CUDA graph.
///
/// Rules (docs: `shared/gpu/README.md` §5): the step reads only tensors that outlive the graph
/// and keep their buffers (update them in place with [`copy_into`]); it makes no host reads and
/// no synchronization; its shapes never change. Its results are copied into output buffers
/// owned by the graph ([`GraphStep::outputs`]), rewritten by each [`GraphStep::replay`].
/// Temporaries inside the step become allocation/free nodes of the graph.
pub struct GraphStep {
    graph: CudaGraph,
    outputs: Vec<Tensor>,
}

impl GraphStep {
    /// Runs `step` `warmup` (≥ 1) times eagerly with candle's H2D parameter cache on (loads the
    /// kernels, caches the small parameter uploads, lets cuBLAS pick its algorithms), then
    /// captures one call on the device's stream (thread-local capture mode).
    pub fn capture(device: &Device, warmup: usize, mut step: impl FnMut() -> Result<Vec<Tensor>>) -> Result<Self> {
        let last = {
            let _cache = param_cache(device)?;
            let mut last = Vec::new();
            for _ in 0..warmup.max(1) {
                last = step()?;
            }
            last
        };
        let outputs = Self::output_buffers(&last)?;
        drop(last);
        Self::capture_into(device, outputs, step)
    }

    /// Captures one call of `step`, which has already run eagerly with the small-upload cache
    /// on ([`param_cache`]) and returned tensors shaped like `like`.
    pub fn capture_warmed(
        device: &Device,
        like: &[Tensor],
        step: impl FnOnce() -> Result<Vec<Tensor>>,
    ) -> Result<Self> {
        Self::capture_into(device, Self::output_buffers(like)?, step)
    }

    /// Buffers for the results `like`, in each result's memory order: the copies into them are
    /// dense passes, which upload no layout parameters (the warm-up never ran them, so a strided
    /// copy would miss candle's parameter cache during capture).
    fn output_buffers(like: &[Tensor]) -> Result<Vec<Tensor>> {
        like.iter().map(crate::layout::zeros_in_order).collect()
    }

    /// Captures one call of `step` whose results are copied into `outputs`.
    fn capture_into(device: &Device, outputs: Vec<Tensor>, step: impl FnOnce() -> Result<Vec<Tensor>>) -> Result<Self> {
        let dev = cuda_device(device)?;
        let _cache = param_cache(device)?;
        device.synchronize()?;
        let stream = dev.cuda_stream();
        stream.begin_capture(sys::CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_THREAD_LOCAL).map_err(err)?;
        let run = (|| -> Result<()> {
            let ys = step()?;
            if ys.len() != outputs.len() {
                bail!(
                    "GraphStep: the step returned {} tensors during capture, {} during warm-up",
                    ys.len(),
                    outputs.len()
                );
            }
            for (o, y) in outputs.iter().zip(&ys) {
                copy_into(o, y)?;
            }
            Ok(())
        })();
        let graph = stream.end_capture(sys::CUgraphInstantiate_flags_enum(0));
        match (run, graph) {
            (Ok(()), Ok(Some(graph))) => Ok(Self { graph, outputs }),
            (Err(e), _) => bail!("GraphStep: capture failed in the step: {e}"),
            (Ok(()), Ok(None)) => bail!("GraphStep: capture produced no graph"),
            (Ok(()), Err(e)) => bail!("GraphStep: end_capture failed: {e}"),
        }
    }

    /// Launches the graph (asynchronous, on the device's stream).
    pub fn replay(&self) -> Result<()> {
        self.graph.launch().map_err(err)
    }

    /// The output buffers, in the order the step returned its tensors.
    pub fn outputs(&self) -> &[Tensor] {
        &self.outputs
    }
}

/// Copies `src` into the buffer of `dst` (same shape), e.g. a new latent into a graph's input.
/// Two permuted views of dense buffers with the same strides (split-head K/V) copy as one dense
/// pass; any other strided source is first gathered into a contiguous buffer.
pub fn copy_into(dst: &Tensor, src: &Tensor) -> Result<()> {
    if dst.dims() != src.dims() {
        bail!("copy_into: shape {:?} into {:?}", src.dims(), dst.dims());
    }
    if dst.rank() == 0 {
        return dst.reshape(1)?.slice_set(&src.reshape(1)?, 0, 0);
    }
    if dst.dtype() == src.dtype() && dst.layout().stride() == src.layout().stride() && !src.is_contiguous() {
        if let Some(order) = dense_order(src) {
            return dst.permute(order.clone())?.slice_set(&src.permute(order)?, 0, 0);
        }
    }
    // slice_set reads a contiguous source: strided views (split heads, narrows) go through a copy
    dst.slice_set(&src.to_dtype(dst.dtype())?.contiguous()?, 0, 0)
}

// ------------------------------------------------------------------ driver-call counters

/// Counts of CUDA driver calls made by this process (candle and cudarc call the driver API
/// directly), from the interposer `benches/gpu/copycount.c` loaded with `LD_PRELOAD`. cuBLAS
/// reaches the driver through `cuGetProcAddress` and is not seen (it copies nothing in a GEMM).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CopyCounts {
    /// `cuMemcpyHtoD*` calls and bytes.
    pub htod: u64,
    pub htod_bytes: u64,
    /// `cuMemcpyDtoH*` calls and bytes.
    pub dtoh: u64,
    pub dtoh_bytes: u64,
    /// `cuMemcpyDtoD*` calls (device-side; no host involvement).
    pub dtod: u64,
    /// `cuMemcpy` / `cuMemcpyAsync` / 2-D / 3-D calls (direction not decoded).
    pub other: u64,
    /// `cuStreamSynchronize`, `cuCtxSynchronize` and `cuEventSynchronize` calls.
    pub syncs: u64,
    /// `cuLaunchKernel*` calls (candle's and the custom kernels; not cuBLAS's).
    pub launches: u64,
    /// `cuGraphLaunch` calls and the host time they took.
    pub graph_launches: u64,
    pub graph_launch_ns: u64,
}

impl CopyCounts {
    /// Host↔device copies (`htod + dtoh + other`).
    pub fn host_copies(&self) -> u64 {
        self.htod + self.dtoh + self.other
    }

    /// `self − earlier`, field by field.
    pub fn since(&self, earlier: &CopyCounts) -> CopyCounts {
        CopyCounts {
            htod: self.htod - earlier.htod,
            htod_bytes: self.htod_bytes - earlier.htod_bytes,
            dtoh: self.dtoh - earlier.dtoh,
            dtoh_bytes: self.dtoh_bytes - earlier.dtoh_bytes,
            dtod: self.dtod - earlier.dtod,
            other: self.other - earlier.other,
            syncs: self.syncs - earlier.syncs,
            launches: self.launches - earlier.launches,
            graph_launches: self.graph_launches - earlier.graph_launches,
            graph_launch_ns: self.graph_launch_ns - earlier.graph_launch_ns,
        }
    }

    /// `self + other`, field by field.
    pub fn add(&mut self, d: &CopyCounts) {
        self.htod += d.htod;
        self.htod_bytes += d.htod_bytes;
        self.dtoh += d.dtoh;
        self.dtoh_bytes += d.dtoh_bytes;
        self.dtod += d.dtod;
        self.other += d.other;
        self.syncs += d.syncs;
        self.launches += d.launches;
        self.graph_launches += d.graph_launches;
        self.graph_launch_ns += d.graph_launch_ns;
    }
}

type CountsFn = unsafe extern "C" fn(*mut u64, i32) -> i32;

fn counts_fn() -> Option<CountsFn> {
    use std::sync::OnceLock;
    extern "C" {
        fn dlsym(handle: *mut std::ffi::c_void, symbol: *const std::ffi::c_char) -> *mut std::ffi::c_void;
    }
    static F: OnceLock<usize> = OnceLock::new();
    // RTLD_DEFAULT (a null handle on glibc): the global symbol scope, where LD_PRELOAD puts it
    let p = *F.get_or_init(|| unsafe { dlsym(std::ptr::null_mut(), c"wamachine_driver_counts".as_ptr()) } as usize);
    // SAFETY: the symbol is the interposer's `int wamachine_driver_counts(uint64_t *, int)`.
    (p != 0).then(|| unsafe { std::mem::transmute::<usize, CountsFn>(p) })
}

/// The driver-call counters since process start, or `None` when the interposer is not loaded
/// (`LD_PRELOAD=libcopycount.so`).
pub fn copy_counts() -> Option<CopyCounts> {
    let f = counts_fn()?;
    let mut v = [0u64; 10];
    // SAFETY: the buffer holds the 10 counters the interposer writes.
    let n = unsafe { f(v.as_mut_ptr(), v.len() as i32) };
    (n == 10).then_some(CopyCounts {
        htod: v[0],
        htod_bytes: v[1],
        dtoh: v[2],
        dtoh_bytes: v[3],
        dtod: v[4],
        other: v[5],
        syncs: v[6],
        launches: v[7],
        graph_launches: v[8],
        graph_launch_ns: v[9],
    })
}
