//! `y = act(x·Wᵀ + b)` as one cuBLASLt matmul (bf16 in and out, f32 accumulation): the bias and
//! GELU-tanh run in the GEMM's epilogue instead of a second pass over `y`, and every GEMM shape
//! runs the fastest of cuBLASLt's heuristic candidates, timed once at the shape's first call
//! outside a CUDA-graph capture (the warm-up). A shape first met inside a capture takes the
//! heuristic's first choice and keeps it in that graph.
//!
//! Column-major view of the row-major tensors: `yᵀ [N, M] = W [N, K] · xᵀ [K, M]`, so `A` is
//! the weight (stored `[K, N]` column-major, op T), `B` is `x` (`[K, M]`, op N), and the bias
//! runs along `yᵀ`'s rows. Each thread gets its own handle and 32 MiB workspace (the episode
//! worker's prefix runs on its own per-thread stream); they and the per-shape descriptors live
//! as long as the process, because captured graphs keep pointing at the workspace.

use std::collections::HashMap;
use std::ffi::c_void;
use std::mem::{size_of, MaybeUninit};
use std::sync::{Mutex, OnceLock};
use std::thread::ThreadId;

use candle_core::cuda_backend::cudarc::cublaslt::{result as lt, sys};
use candle_core::cuda_backend::cudarc::driver::{sys as driver, CudaSlice, CudaStream, DevicePtr, DevicePtrMut};
use candle_core::cuda_backend::WrapErr;
use candle_core::op::BackpropOp;
use candle_core::{bail, CudaStorage, DType, Device, Result, Storage, Tensor};
use half::bf16;

/// What the epilogue applies after `x·Wᵀ`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum Epilogue {
    /// `+ b`.
    Bias,
    /// `GELU_tanh(· + b)`.
    GeluBias,
}

impl Epilogue {
    fn code(self) -> sys::cublasLtEpilogue_t {
        match self {
            Epilogue::Bias => sys::cublasLtEpilogue_t::CUBLASLT_EPILOGUE_BIAS,
            Epilogue::GeluBias => sys::cublasLtEpilogue_t::CUBLASLT_EPILOGUE_GELU_BIAS,
        }
    }
}

const WORKSPACE_BYTES: usize = 32 << 20;
/// Heuristic candidates timed per shape (at the DiTs' shapes cuBLASLt offers 7-8).
const CANDIDATES: usize = 16;
const TIMED_RUNS: usize = 3;
/// cuBLASLt's default `CUBLASLT_MATMUL_PREF_MIN_ALIGNMENT_*_BYTES`.
const OPERAND_ALIGN: u64 = 256;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Shape {
    m: u64,
    n: u64,
    k: u64,
    epilogue: Epilogue,
}

/// The descriptors and chosen algorithm of one shape.
struct Plan {
    desc: sys::cublasLtMatmulDesc_t,
    a: sys::cublasLtMatrixLayout_t,
    b: sys::cublasLtMatrixLayout_t,
    c: sys::cublasLtMatrixLayout_t,
    candidates: Vec<sys::cublasLtMatmulHeuristicResult_t>,
    chosen: usize,
    timed: bool,
    /// GPU ms per call of the chosen candidate and of the heuristic's first, when timed.
    chosen_ms: f32,
    first_ms: f32,
}

/// One GEMM shape's plan as chosen ([`plans`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PlanReport {
    /// `y [M, N] = x [M, K] · Wᵀ`.
    pub m: u64,
    pub n: u64,
    pub k: u64,
    /// Whether the epilogue adds GELU-tanh after the bias.
    pub gelu: bool,
    /// Heuristic candidates, the rank of the chosen one among them (0 = the heuristic's first).
    pub candidates: usize,
    pub chosen: usize,
    /// GPU µs per call of the chosen candidate and of the heuristic's first (0 when untimed: a
    /// shape first met inside a capture).
    pub chosen_us: f64,
    pub first_us: f64,
}

/// Every GEMM shape planned so far in this process, sorted by shape.
pub fn plans() -> Vec<PlanReport> {
    let Ok(st) = state().lock() else { return Vec::new() };
    let mut out: Vec<PlanReport> = st
        .plans
        .iter()
        .map(|(s, p)| PlanReport {
            m: s.m,
            n: s.n,
            k: s.k,
            gelu: s.epilogue == Epilogue::GeluBias,
            candidates: p.candidates.len(),
            chosen: p.chosen,
            chosen_us: f64::from(p.chosen_ms) * 1e3,
            first_us: f64::from(p.first_ms) * 1e3,
        })
        .collect();
    out.sort_by_key(|r| (r.m, r.n, r.k, r.gelu));
    out
}

struct ThreadLt {
    handle: sys::cublasLtHandle_t,
    /// Kept alive for the process (graphs captured with it point at it).
    _workspace: CudaSlice<u8>,
    workspace: driver::CUdeviceptr,
}

#[derive(Default)]
struct State {
    threads: HashMap<ThreadId, ThreadLt>,
    plans: HashMap<Shape, Plan>,
}

// SAFETY: the raw cuBLASLt handles and descriptors are only used under the state's mutex.
unsafe impl Send for State {}

fn state() -> &'static Mutex<State> {
    static STATE: OnceLock<Mutex<State>> = OnceLock::new();
    STATE.get_or_init(|| Mutex::new(State::default()))
}

fn lt_err(what: &str, shape: &Shape, e: impl std::fmt::Debug) -> candle_core::Error {
    candle_core::Error::Msg(format!(
        "cuBLASLt {what} for [{}×{}]·[{}×{}]ᵀ ({:?}): {e:?}",
        shape.m, shape.k, shape.n, shape.k, shape.epilogue
    ))
}

impl Plan {
    /// Descriptors for `shape` and up to [`CANDIDATES`] heuristic algorithms.
    fn new(handle: sys::cublasLtHandle_t, shape: &Shape) -> Result<Self> {
        let e = |w: &str, err| lt_err(w, shape, err);
        let bf = sys::cudaDataType_t::CUDA_R_16BF;
        let desc =
            lt::create_matmul_desc(sys::cublasComputeType_t::CUBLAS_COMPUTE_32F, sys::cudaDataType_t::CUDA_R_32F)
                .map_err(|x| e("matmul descriptor", x))?;
        let set = |attr, ptr: *const c_void, size| unsafe { lt::set_matmul_desc_attribute(desc, attr, ptr, size) };
        let op_t: i32 = 1; // cublasOperation_t CUBLAS_OP_T
        let epi = shape.epilogue.code();
        set(sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_TRANSA, &op_t as *const _ as _, size_of::<i32>())
            .map_err(|x| e("transpose attribute", x))?;
        set(
            sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_EPILOGUE,
            &epi as *const _ as _,
            size_of::<sys::cublasLtEpilogue_t>(),
        )
        .map_err(|x| e("epilogue attribute", x))?;
        let (m, n, k) = (shape.m, shape.n, shape.k);
        let a = lt::create_matrix_layout(bf, k, n, k as i64).map_err(|x| e("layout of W", x))?;
        let b = lt::create_matrix_layout(bf, k, m, k as i64).map_err(|x| e("layout of x", x))?;
        let c = lt::create_matrix_layout(bf, n, m, n as i64).map_err(|x| e("layout of y", x))?;
        let pref = lt::create_matmul_pref().map_err(|x| e("preference", x))?;
        let ws = WORKSPACE_BYTES;
        let mut results: Vec<MaybeUninit<sys::cublasLtMatmulHeuristicResult_t>> =
            (0..CANDIDATES).map(|_| MaybeUninit::zeroed()).collect();
        let mut count = 0i32;
        let status = unsafe {
            lt::set_matmul_pref_attribute(
                pref,
                sys::cublasLtMatmulPreferenceAttributes_t::CUBLASLT_MATMUL_PREF_MAX_WORKSPACE_BYTES,
                &ws as *const _ as _,
                size_of::<usize>(),
            )
            .and_then(|()| {
                sys::cublasLtMatmulAlgoGetHeuristic(
                    handle,
                    desc,
                    a,
                    b,
                    c,
                    c,
                    pref,
                    CANDIDATES as i32,
                    results.as_mut_ptr() as *mut sys::cublasLtMatmulHeuristicResult_t,
                    &mut count,
                )
                .result()
            })
        };
        unsafe { lt::destroy_matmul_pref(pref) }.map_err(|x| e("preference", x))?;
        status.map_err(|x| e("heuristic", x))?;
        let candidates: Vec<_> = results[..count.max(0) as usize]
            .iter()
            .map(|r| unsafe { r.assume_init() })
            .filter(|r| r.state == sys::cublasStatus_t::CUBLAS_STATUS_SUCCESS && r.workspaceSize <= ws)
            .collect();
        if candidates.is_empty() {
            bail!("cuBLASLt has no algorithm for [{m}×{k}]·[{n}×{k}]ᵀ ({:?})", shape.epilogue);
        }
        Ok(Self { desc, a, b, c, candidates, chosen: 0, timed: false, chosen_ms: 0.0, first_ms: 0.0 })
    }
}

/// Raw pointers of one call.
struct Operands {
    w: driver::CUdeviceptr,
    x: driver::CUdeviceptr,
    y: driver::CUdeviceptr,
    bias: driver::CUdeviceptr,
}

fn launch(
    lt: &ThreadLt,
    plan: &Plan,
    algo: usize,
    ops: &Operands,
    stream: driver::CUstream,
    shape: &Shape,
) -> Result<()> {
    let (alpha, beta) = (1f32, 0f32);
    unsafe {
        lt::set_matmul_desc_attribute(
            plan.desc,
            sys::cublasLtMatmulDescAttributes_t::CUBLASLT_MATMUL_DESC_BIAS_POINTER,
            &ops.bias as *const _ as _,
            size_of::<driver::CUdeviceptr>(),
        )
        .map_err(|x| lt_err("bias attribute", shape, x))?;
        lt::matmul(
            lt.handle,
            plan.desc,
            &alpha as *const f32 as _,
            &beta as *const f32 as _,
            ops.w as *const c_void,
            plan.a,
            ops.x as *const c_void,
            plan.b,
            ops.y as *const c_void,
            plan.c,
            ops.y as *mut c_void,
            plan.c,
            &plan.candidates[algo].algo,
            lt.workspace as *mut c_void,
            WORKSPACE_BYTES,
            stream as _,
        )
        .map_err(|x| lt_err("matmul", shape, x))
    }
}

/// Times each candidate of `plan` on `stream` and keeps the fastest (errors drop a candidate).
fn choose(lt: &ThreadLt, plan: &mut Plan, ops: &Operands, s: &CudaStream, shape: &Shape) -> Result<()> {
    let ctx = s.context();
    let timing = Some(driver::CUevent_flags::CU_EVENT_DEFAULT); // `None` would disable timing
    let (start, stop) = (ctx.new_event(timing).w()?, ctx.new_event(timing).w()?);
    let mut best: Option<(f32, usize)> = None;
    for i in 0..plan.candidates.len() {
        if launch(lt, plan, i, ops, s.cu_stream(), shape).is_err() {
            continue;
        }
        start.record(s).w()?;
        let ok = (0..TIMED_RUNS).all(|_| launch(lt, plan, i, ops, s.cu_stream(), shape).is_ok());
        stop.record(s).w()?;
        stop.synchronize().w()?;
        let ms = start.elapsed_ms(&stop).w()? / TIMED_RUNS as f32;
        if ok && i == 0 {
            plan.first_ms = ms;
        }
        if ok && best.is_none_or(|(b, _)| ms < b) {
            best = Some((ms, i));
        }
    }
    let Some((ms, i)) = best else { bail!("cuBLASLt: every candidate failed for {shape:?}") };
    (plan.chosen, plan.chosen_ms, plan.timed) = (i, ms, true);
    Ok(())
}

fn capturing(stream: &CudaStream) -> Result<bool> {
    Ok(stream.capture_status().w()? != driver::CUstreamCaptureStatus::CU_STREAM_CAPTURE_STATUS_NONE)
}

/// `act(x·Wᵀ + b)` for contiguous bf16 `x [.., K]`, `w [N, K]`, `b [N]`; `None` when this
/// thread has no workspace yet and the stream is capturing, or an operand is not 256-byte
/// aligned (the caller's GEMM + bias kernel runs instead).
pub(crate) fn linear(x: &Tensor, w: &Tensor, b: &Tensor, epilogue: Epilogue) -> Result<Option<Tensor>> {
    let Device::Cuda(dev) = x.device() else { bail!("lt_gemm: not a CUDA tensor") };
    for (name, t) in [("x", x), ("weight", w), ("bias", b)] {
        if t.dtype() != DType::BF16 || !t.is_contiguous() {
            bail!("lt_gemm: {name} must be contiguous bf16, got {:?} {:?}", t.dtype(), t.dims());
        }
    }
    let (n, k) = w.dims2()?;
    if x.dim(candle_core::D::Minus1)? != k || b.dims() != [n] {
        bail!("lt_gemm: x {:?}, weight {:?}, bias {:?} do not match", x.dims(), w.dims(), b.dims());
    }
    let m = x.elem_count() / k.max(1);
    let shape = Shape { m: m as u64, n: n as u64, k: k as u64, epilogue };
    let stream = dev.cuda_stream();
    let mut guard = state().lock().map_err(|_| candle_core::Error::Msg("lt_gemm: poisoned".into()))?;
    let st = &mut *guard;
    let tid = std::thread::current().id();
    if let std::collections::hash_map::Entry::Vacant(slot) = st.threads.entry(tid) {
        if capturing(&stream)? {
            return Ok(None);
        }
        let handle = lt::create_handle().map_err(|x| lt_err("handle", &shape, x))?;
        let buffer = unsafe { dev.alloc::<u8>(WORKSPACE_BYTES) }?;
        let workspace = buffer.device_ptr(&stream).0;
        slot.insert(ThreadLt { handle, _workspace: buffer, workspace });
    }
    let lt = &st.threads[&tid];
    if let std::collections::hash_map::Entry::Vacant(e) = st.plans.entry(shape) {
        e.insert(Plan::new(lt.handle, &shape)?);
    }
    let plan = st.plans.get_mut(&shape).expect("inserted above");

    let mut y = unsafe { dev.alloc::<bf16>(m * n) }?;
    let (xs, xl) = x.storage_and_layout();
    let (ws, wl) = w.storage_and_layout();
    let (bs, bl) = b.storage_and_layout();
    let slice = |s: &Storage, l: &candle_core::Layout| -> Result<driver::CUdeviceptr> {
        match s {
            Storage::Cuda(c) => {
                let v = c.as_cuda_slice::<bf16>()?.slice(l.start_offset()..);
                let ptr = v.device_ptr(&stream).0;
                Ok(ptr)
            }
            _ => bail!("lt_gemm: not a CUDA tensor"),
        }
    };
    let ops =
        Operands { w: slice(&ws, wl)?, x: slice(&xs, xl)?, bias: slice(&bs, bl)?, y: y.device_ptr_mut(&stream).0 };
    // the heuristic's candidates assume cuBLASLt's default operand alignment (256 bytes); a view
    // into the middle of a buffer takes the GEMM + bias kernel path instead
    if [ops.w, ops.x, ops.y, ops.bias].iter().any(|p| p % OPERAND_ALIGN != 0) {
        return Ok(None);
    }
    // the capture query is a driver call: only a shape still to be timed asks it
    if !plan.timed && !capturing(&stream)? {
        choose(lt, plan, &ops, &stream, &shape)?;
    }
    launch(lt, plan, plan.chosen, &ops, stream.cu_stream(), &shape)?;
    drop((xs, ws, bs));
    let out = Tensor::from_storage(
        Storage::Cuda(CudaStorage::wrap_cuda_slice(y, dev.clone())),
        x.shape().dims()[..x.rank() - 1].iter().copied().chain([n]).collect::<Vec<_>>(),
        BackpropOp::none(),
        false,
    );
    Ok(Some(out))
}
