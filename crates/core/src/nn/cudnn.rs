//! cuDNN 2-D convolutions over views of candle CUDA tensors (feature `cuda`).
//!
//! One call is `y = conv2d(x, w) + β·y` with β ∈ {0, 1} on an NCHW batch, so a caller can sum
//! several convolutions into one output in place (the temporal taps of a causal conv3d, see
//! [`super::video::causal_conv`]). cuDNN handles are not thread-safe: each thread keeps one per
//! device, on candle's stream, and per shape the descriptors and the algorithm that cuDNN's own
//! timing picked (`cudnnFindConvolutionForwardAlgorithm`, run once at the first call).
//!
//! bf16 convolutions accumulate in f32 (cuDNN's pseudo-bf16 config) with tensor cores allowed;
//! f32 ones are restricted to FMA math (no TF32), so they stay a reference-grade path.

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::c_void;

use candle_core::cuda_backend::cudarc::cudnn::{result, sys, CudnnError};
use candle_core::cuda_backend::cudarc::driver::{CudaView, CudaViewMut, DevicePtr, DevicePtrMut};
use candle_core::cuda_backend::{CudaDType, DeviceId};
use candle_core::{bail, CudaDevice, DType, Result};

fn err(e: CudnnError, what: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!("cuDNN {what}: {e:?}"))
}

/// One NCHW convolution: `x` [n, cin, h, w] ⋆ `w` [cout, cin, kh, kw], symmetric zero padding,
/// equal strides, no dilation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) struct ConvShape {
    pub dtype: DType,
    pub n: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub padding: usize,
    pub stride: usize,
}

impl ConvShape {
    /// Output height and width: `(h + 2p − kh)/s + 1`, `(w + 2p − kw)/s + 1`.
    pub fn out_hw(&self) -> Result<(usize, usize)> {
        let (h, w) = (self.h + 2 * self.padding, self.w + 2 * self.padding);
        if h < self.kh || w < self.kw || self.stride == 0 {
            bail!(
                "conv2d: {}×{} input (padding {}) is smaller than the {}×{} kernel",
                self.h,
                self.w,
                self.padding,
                self.kh,
                self.kw
            )
        }
        Ok(((h - self.kh) / self.stride + 1, (w - self.kw) / self.stride + 1))
    }

    fn data_type(&self) -> Result<sys::cudnnDataType_t> {
        match self.dtype {
            DType::F32 => Ok(sys::cudnnDataType_t::CUDNN_DATA_FLOAT),
            DType::BF16 => Ok(sys::cudnnDataType_t::CUDNN_DATA_BFLOAT16),
            d => bail!("cuDNN conv2d: unsupported dtype {d:?}"),
        }
    }
}

fn dims(v: &[usize]) -> Result<[i32; 4]> {
    let mut out = [0i32; 4];
    for (o, &d) in out.iter_mut().zip(v) {
        *o = i32::try_from(d)
            .map_err(|_| candle_core::Error::Msg(format!("cuDNN conv2d: dimension {d} exceeds i32")))?;
    }
    Ok(out)
}

/// The descriptors and the chosen algorithm of one [`ConvShape`].
struct Plan {
    x: sys::cudnnTensorDescriptor_t,
    w: sys::cudnnFilterDescriptor_t,
    y: sys::cudnnTensorDescriptor_t,
    conv: sys::cudnnConvolutionDescriptor_t,
    algo: sys::cudnnConvolutionFwdAlgo_t,
    workspace: usize,
}

impl Plan {
    fn new(handle: sys::cudnnHandle_t, s: &ConvShape) -> Result<Self> {
        let (ho, wo) = s.out_hw()?;
        let dt = s.data_type()?;
        let nchw = sys::cudnnTensorFormat_t::CUDNN_TENSOR_NCHW;
        let mut plan = Plan {
            x: result::create_tensor_descriptor().map_err(|e| err(e, "tensor descriptor"))?,
            w: std::ptr::null_mut(),
            y: std::ptr::null_mut(),
            conv: std::ptr::null_mut(),
            algo: sys::cudnnConvolutionFwdAlgo_t::CUDNN_CONVOLUTION_FWD_ALGO_IMPLICIT_GEMM,
            workspace: 0,
        };
        plan.w = result::create_filter_descriptor().map_err(|e| err(e, "filter descriptor"))?;
        plan.y = result::create_tensor_descriptor().map_err(|e| err(e, "tensor descriptor"))?;
        plan.conv = result::create_convolution_descriptor().map_err(|e| err(e, "convolution descriptor"))?;
        let p = s.padding as i32;
        let st = s.stride as i32;
        let math = if s.dtype == DType::F32 {
            sys::cudnnMathType_t::CUDNN_FMA_MATH
        } else {
            sys::cudnnMathType_t::CUDNN_DEFAULT_MATH
        };
        unsafe {
            result::set_tensor4d_descriptor(plan.x, nchw, dt, dims(&[s.n, s.cin, s.h, s.w])?)
                .map_err(|e| err(e, "input descriptor"))?;
            result::set_filter4d_descriptor(plan.w, dt, nchw, dims(&[s.cout, s.cin, s.kh, s.kw])?)
                .map_err(|e| err(e, "filter descriptor"))?;
            result::set_tensor4d_descriptor(plan.y, nchw, dt, dims(&[s.n, s.cout, ho, wo])?)
                .map_err(|e| err(e, "output descriptor"))?;
            result::set_convolution2d_descriptor(
                plan.conv,
                p,
                p,
                st,
                st,
                1,
                1,
                sys::cudnnConvolutionMode_t::CUDNN_CROSS_CORRELATION,
                sys::cudnnDataType_t::CUDNN_DATA_FLOAT,
            )
            .map_err(|e| err(e, "convolution descriptor"))?;
            result::set_convolution_math_type(plan.conv, math).map_err(|e| err(e, "math type"))?;
        }
        let (algo, math) = plan.fastest(handle)?;
        unsafe { result::set_convolution_math_type(plan.conv, math).map_err(|e| err(e, "math type"))? };
        plan.algo = algo;
        plan.workspace = unsafe {
            result::get_convolution_forward_workspace_size(handle, plan.x, plan.w, plan.conv, plan.y, algo)
                .map_err(|e| err(e, "workspace size"))?
        };
        Ok(plan)
    }

    /// cuDNN's timed choice (`cudnnFindConvolutionForwardAlgorithm`: every algorithm that fits
    /// in memory, run once), falling back to its heuristic ranking when timing fails.
    fn fastest(&self, handle: sys::cudnnHandle_t) -> Result<(sys::cudnnConvolutionFwdAlgo_t, sys::cudnnMathType_t)> {
        const COUNT: usize = 8;
        let mut returned = 0i32;
        let mut perf: [sys::cudnnConvolutionFwdAlgoPerf_t; COUNT] = unsafe { std::mem::zeroed() };
        let found = unsafe {
            sys::cudnnFindConvolutionForwardAlgorithm(
                handle,
                self.x,
                self.w,
                self.conv,
                self.y,
                COUNT as i32,
                &mut returned,
                perf.as_mut_ptr(),
            )
        };
        if found != sys::cudnnStatus_t::CUDNN_STATUS_SUCCESS {
            unsafe {
                result::get_convolution_forward_algorithm(
                    handle,
                    self.x,
                    self.w,
                    self.conv,
                    self.y,
                    COUNT as i32,
                    &mut returned,
                    perf.as_mut_ptr(),
                )
                .map_err(|e| err(e, "algorithm heuristics"))?
            };
        }
        perf[..returned.max(0) as usize]
            .iter()
            .find(|p| p.status == sys::cudnnStatus_t::CUDNN_STATUS_SUCCESS)
            .map(|p| (p.algo, p.mathType))
            .ok_or_else(|| candle_core::Error::Msg("cuDNN conv2d: no algorithm supports this convolution".into()))
    }
}

impl Drop for Plan {
    fn drop(&mut self) {
        unsafe {
            let _ = result::destroy_tensor_descriptor(self.x);
            let _ = result::destroy_filter_descriptor(self.w);
            let _ = result::destroy_tensor_descriptor(self.y);
            let _ = result::destroy_convolution_descriptor(self.conv);
        }
    }
}

/// A thread's cuDNN handle for one device and the plans made with it.
struct Handle {
    handle: sys::cudnnHandle_t,
    plans: HashMap<ConvShape, Plan>,
}

impl Drop for Handle {
    fn drop(&mut self) {
        self.plans.clear();
        unsafe {
            let _ = result::destroy_handle(self.handle);
        }
    }
}

thread_local! {
    static HANDLES: RefCell<HashMap<DeviceId, Handle>> = RefCell::new(HashMap::new());
}

/// `y = conv2d(x, w) + β·y`, β = 1 when `accumulate`, else 0 (then `y` is only written).
/// `x`, `w`, `y` are dense NCHW views of `shape`'s sizes in its dtype `T`.
pub(crate) fn conv2d<T: CudaDType>(
    dev: &CudaDevice,
    shape: &ConvShape,
    x: &CudaView<T>,
    w: &CudaView<T>,
    y: &mut CudaViewMut<T>,
    accumulate: bool,
) -> Result<()> {
    let (ho, wo) = shape.out_hw()?;
    let need = [
        (x.len(), shape.n * shape.cin * shape.h * shape.w, "input"),
        (w.len(), shape.cout * shape.cin * shape.kh * shape.kw, "filter"),
        (y.len(), shape.n * shape.cout * ho * wo, "output"),
    ];
    for (have, want, what) in need {
        if have != want {
            bail!("cuDNN conv2d: {what} view holds {have} elements, the shape needs {want}")
        }
    }
    let stream = dev.cuda_stream();
    HANDLES.with(|handles| {
        let mut handles = handles.borrow_mut();
        let h = match handles.entry(dev.id()) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                let handle = result::create_handle().map_err(|e| err(e, "create handle"))?;
                unsafe { result::set_stream(handle, stream.cu_stream() as sys::cudaStream_t) }
                    .map_err(|e| err(e, "set stream"))?;
                e.insert(Handle { handle, plans: HashMap::new() })
            }
        };
        let handle = h.handle;
        let plan = match h.plans.entry(*shape) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(Plan::new(handle, shape)?),
        };
        let mut workspace = if plan.workspace > 0 { Some(unsafe { dev.alloc::<u8>(plan.workspace)? }) } else { None };
        let (alpha, beta) = (1f32, if accumulate { 1f32 } else { 0f32 });
        let (xp, _rx) = x.device_ptr(&stream);
        let (wp, _rw) = w.device_ptr(&stream);
        let (yp, _ry) = y.device_ptr_mut(&stream);
        let (ws, _rws) = match workspace.as_mut() {
            Some(ws) => {
                let (p, r) = ws.device_ptr_mut(&stream);
                (p as *mut c_void, Some(r))
            }
            None => (std::ptr::null_mut(), None),
        };
        unsafe {
            result::convolution_forward(
                handle,
                &alpha as *const f32 as *const c_void,
                plan.x,
                xp as *const c_void,
                plan.w,
                wp as *const c_void,
                plan.conv,
                plan.algo,
                ws,
                plan.workspace,
                &beta as *const f32 as *const c_void,
                plan.y,
                yp as *mut c_void,
            )
        }
        .map_err(|e| err(e, "convolution forward"))
    })
}
