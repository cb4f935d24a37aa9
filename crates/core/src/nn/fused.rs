//! Fused GPU kernels behind the ordinary `nn` functions.
//!
//! Every function of [`crate::nn`] that has a fused kernel (`kernels/*.cu`, loaded as PTX)
//! checks [`applies`] first: on a CUDA tensor, with the kernel enabled and the layout supported,
//! it runs the kernel; otherwise — always on the CPU — it runs the candle-op composition, which
//! is the reference path and stays bit-identical to what it was. Models therefore keep one code
//! path for every device.
//!
//! The kernels compute in f32 and round once at the store, so on the GPU they are at least as
//! accurate as the composition they replace (which rounds after every op in bf16).
//! [`set_enabled`] switches kernels off one by one (the profiler's "candle baseline" and
//! correctness tests); [`configure_from_env`] reads `WAMACHINE_FUSED` (`0`/`off`, `all`, or a
//! comma list such as `attention,layer_norm`).

use std::sync::atomic::{AtomicU32, Ordering};

use candle_core::{DType, Tensor};

/// One fused kernel family (a bit of the enable mask).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Kernel {
    /// Flash attention (bf16, head dim 32/64/128): scale, additive mask, online softmax, P·V.
    FlashAttention = 1,
    /// Softmax of the unfused attention path: scale + mask + softmax with f32 internals.
    Softmax = 2,
    /// LayerNorm (affine or not), optionally fused with the AdaLN modulation.
    LayerNorm = 4,
    /// RMSNorm with f32 statistics, any activation dtype, no casts.
    RmsNorm = 8,
    /// `x·(1 + scale) + shift` in one pass.
    Modulate = 16,
    /// `h + gate·y` in one pass.
    GatedAdd = 32,
    /// Bias add (+ activation) after a bias-free GEMM.
    BiasAct = 64,
    /// RoPE with f32 tables and f32 math on bf16/f32 activations.
    Rope = 128,
    /// bf16 linear as one cuBLASLt matmul: bias (+ GELU-tanh) in the epilogue, the fastest
    /// heuristic candidate per shape (timed at the warm-up).
    LtGemm = 256,
    /// Flash attention on a grid too small to fill the GPU splits the keys over blocks and
    /// merges the partial softmaxes (flash-decoding; Fast-WAM's 32 action queries).
    SplitKeys = 512,
    /// Flash attention on grids that fill the GPU: 128 query rows per block, each warp two
    /// 16-row MMA tiles that share every K/V fragment it reads (Cosmos's 1764 tokens).
    FlashWide = 1024,
    /// Convolutions of the video VAEs through cuDNN: a causal conv3d as its temporal taps
    /// accumulated in place, bias and residual in one pass after them.
    Conv = 2048,
    /// The VAEs' RMS norm over the channel axis, fused with the SiLU that follows it.
    ChannelNorm = 4096,
}

impl Kernel {
    pub const ALL: [Kernel; 13] = [
        Kernel::FlashAttention,
        Kernel::Softmax,
        Kernel::LayerNorm,
        Kernel::RmsNorm,
        Kernel::Modulate,
        Kernel::GatedAdd,
        Kernel::BiasAct,
        Kernel::Rope,
        Kernel::LtGemm,
        Kernel::SplitKeys,
        Kernel::FlashWide,
        Kernel::Conv,
        Kernel::ChannelNorm,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Kernel::FlashAttention => "attention",
            Kernel::Softmax => "softmax",
            Kernel::LayerNorm => "layer_norm",
            Kernel::RmsNorm => "rms_norm",
            Kernel::Modulate => "modulate",
            Kernel::GatedAdd => "gated_add",
            Kernel::BiasAct => "bias_act",
            Kernel::Rope => "rope",
            Kernel::LtGemm => "lt_gemm",
            Kernel::SplitKeys => "split_keys",
            Kernel::FlashWide => "flash_wide",
            Kernel::Conv => "conv",
            Kernel::ChannelNorm => "channel_norm",
        }
    }

    fn bit(self) -> u32 {
        self as u32
    }
}

static ENABLED: AtomicU32 = AtomicU32::new(u32::MAX);

/// Enables or disables one kernel family (process-wide).
pub fn set_enabled(kernel: Kernel, on: bool) {
    if on {
        ENABLED.fetch_or(kernel.bit(), Ordering::Relaxed);
    } else {
        ENABLED.fetch_and(!kernel.bit(), Ordering::Relaxed);
    }
}

/// Enables exactly the given families.
pub fn set_only(kernels: &[Kernel]) {
    ENABLED.store(kernels.iter().fold(0, |m, k| m | k.bit()), Ordering::Relaxed);
}

/// Enables (`true`) or disables every family.
pub fn set_all(on: bool) {
    ENABLED.store(if on { u32::MAX } else { 0 }, Ordering::Relaxed);
}

pub fn is_enabled(kernel: Kernel) -> bool {
    ENABLED.load(Ordering::Relaxed) & kernel.bit() != 0
}

/// The enabled families.
pub fn enabled() -> Vec<Kernel> {
    Kernel::ALL.into_iter().filter(|k| is_enabled(*k)).collect()
}

/// Reads `WAMACHINE_FUSED`: unset or `all`/`1`/`on` = every kernel; `0`/`off`/`none` = none;
/// otherwise a comma-separated list of [`Kernel::name`]s. Returns an error for an unknown name.
pub fn configure_from_env() -> Result<(), String> {
    let Ok(v) = std::env::var("WAMACHINE_FUSED") else { return Ok(()) };
    match v.trim() {
        "" | "all" | "1" | "on" => set_all(true),
        "0" | "off" | "none" => set_all(false),
        list => {
            let mut ks = Vec::new();
            for name in list.split(',').map(str::trim) {
                let k = Kernel::ALL.into_iter().find(|k| k.name() == name);
                ks.push(k.ok_or_else(|| format!("WAMACHINE_FUSED: unknown kernel `{name}`"))?);
            }
            set_only(&ks);
        }
    }
    Ok(())
}

/// Whether `kernel` runs for tensors on `x`'s device: CUDA build, CUDA tensor, kernel enabled,
/// no gradient tracking (the kernels have no backward).
pub fn applies(kernel: Kernel, x: &Tensor) -> bool {
    cfg!(feature = "cuda") && x.device().is_cuda() && !x.track_op() && is_enabled(kernel)
}

/// The floating dtypes the row kernels are built for.
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
pub(crate) fn kernel_dtype(dtype: DType) -> bool {
    matches!(dtype, DType::F32 | DType::BF16)
}

/// How a per-group modulation tensor `m` broadcast over `x` `[..., D]` is addressed: row `r` of
/// `x` (all leading dims flattened) reads `m` at `start + (r / rows_per_group)·group_stride + d`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GroupRows {
    /// `x`'s rows (product of the leading dims).
    pub rows: usize,
    /// Consecutive rows sharing one modulation row.
    pub rows_per_group: usize,
    /// Element stride between modulation rows (0 for a single group).
    pub group_stride: usize,
    /// Element offset of the first modulation row in `m`'s storage.
    pub start: usize,
}

/// The [`GroupRows`] of `m` against `x`, or `None` when `m` does not broadcast as contiguous
/// per-group rows: `m`'s dims (right-aligned) must equal `x`'s on a leading prefix and be 1
/// after it, with the last dim equal and of stride 1, and the prefix must flatten to one stride.
/// Covers `[B, T, 1, 1, D]` over `[B, T, Hp, Wp, D]` (per-frame AdaLN), `[1, G, 1, D]` over
/// `[1, G, S, D]` and `[1, 1, D]` over `[B, L, D]`.
pub fn group_rows(x_dims: &[usize], m_dims: &[usize], m_stride: &[usize], m_start: usize) -> Option<GroupRows> {
    let r = x_dims.len();
    if r == 0 || m_dims.len() > r || m_dims.len() != m_stride.len() {
        return None;
    }
    let pad = r - m_dims.len();
    let md = |i: usize| if i < pad { 1 } else { m_dims[i - pad] };
    let ms = |i: usize| if i < pad { 0 } else { m_stride[i - pad] };
    let d = x_dims[r - 1];
    if md(r - 1) != d || (d > 1 && ms(r - 1) != 1) {
        return None;
    }
    // split: first index from which every leading m dim is 1
    let mut split = r - 1;
    while split > 0 && md(split - 1) == 1 {
        split -= 1;
    }
    if (0..split).any(|i| md(i) != x_dims[i]) {
        return None;
    }
    let rows: usize = x_dims[..r - 1].iter().product();
    let groups: usize = x_dims[..split].iter().product();
    if groups == 0 || rows == 0 {
        return None;
    }
    // the prefix dims of size > 1 must flatten to one stride
    let mut group_stride = 0;
    let mut expect: Option<usize> = None;
    for i in (0..split).rev() {
        if md(i) == 1 {
            continue;
        }
        match expect {
            None => group_stride = ms(i),
            Some(e) if ms(i) != e => return None,
            Some(_) => {}
        }
        expect = Some(ms(i) * md(i));
    }
    if groups > 1 && group_stride < d {
        return None;
    }
    Some(GroupRows { rows, rows_per_group: rows / groups, group_stride, start: m_start })
}

/// [`group_rows`] for tensors.
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
pub(crate) fn group_rows_of(x: &Tensor, m: &Tensor) -> Option<GroupRows> {
    let l = m.layout();
    group_rows(x.dims(), m.dims(), l.stride(), l.start_offset())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor, D};

    #[test]
    fn group_rows_cover_the_model_layouts() {
        // Cosmos: m = chunk of [B, T, 3D] then unsqueeze(2).unsqueeze(2) over [B, T, Hp, Wp, D]
        let raw = Tensor::zeros((1, 9, 3 * 16), DType::F32, &Device::Cpu).unwrap();
        let c = raw.chunk(3, D::Minus1).unwrap();
        let m = c[1].unsqueeze(2).unwrap().unsqueeze(2).unwrap();
        let x = Tensor::zeros((1, 9, 14, 14, 16), DType::F32, &Device::Cpu).unwrap();
        let g = group_rows_of(&x, &m).unwrap();
        assert_eq!(g, GroupRows { rows: 9 * 196, rows_per_group: 196, group_stride: 48, start: 16 });
        // B = 2 with a [B, T, 3D] parent: the prefix (b, t) flattens to one stride (t·48)
        let raw = Tensor::zeros((2, 3, 48), DType::F32, &Device::Cpu).unwrap();
        let m = raw.chunk(3, D::Minus1).unwrap()[2].unsqueeze(2).unwrap();
        let x = Tensor::zeros((2, 3, 5, 16), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            group_rows_of(&x, &m).unwrap(),
            GroupRows { rows: 30, rows_per_group: 5, group_stride: 48, start: 32 }
        );
        // Fast-WAM: [1, G, 1, D] narrow of [G, 6, D] over [1, G, S/G, D]
        let t = Tensor::zeros((3, 6, 16), DType::F32, &Device::Cpu).unwrap();
        let m = t.narrow(1, 4, 1).unwrap().unsqueeze(0).unwrap();
        let x = Tensor::zeros((1, 3, 10, 16), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            group_rows_of(&x, &m).unwrap(),
            GroupRows { rows: 30, rows_per_group: 10, group_stride: 96, start: 64 }
        );
        // Motus: [1, 1, D] over [1, L, D]: a single group
        let m = Tensor::zeros((1, 6, 16), DType::F32, &Device::Cpu).unwrap().chunk(6, 1).unwrap()[3].clone();
        let x = Tensor::zeros((1, 7, 16), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(
            group_rows_of(&x, &m).unwrap(),
            GroupRows { rows: 7, rows_per_group: 7, group_stride: 0, start: 48 }
        );
        // not per-row broadcasts
        let x = Tensor::zeros((2, 4, 16), DType::F32, &Device::Cpu).unwrap();
        let m = Tensor::zeros((1, 4, 16), DType::F32, &Device::Cpu).unwrap(); // varies on the inner axis only
        assert!(group_rows_of(&x, &m).is_none());
        let m = Tensor::zeros((2, 1, 8), DType::F32, &Device::Cpu).unwrap(); // wrong width
        assert!(group_rows_of(&x, &m).is_none());
        let m = Tensor::zeros((16, 2), DType::F32, &Device::Cpu).unwrap().t().unwrap().unsqueeze(1).unwrap();
        assert!(group_rows_of(&x, &m).is_none(), "strided last dim");
    }

    #[test]
    fn enable_mask_and_env_names() {
        let names: Vec<_> = Kernel::ALL.iter().map(|k| k.name()).collect();
        let mut dedup = names.clone();
        dedup.dedup();
        assert_eq!(names.len(), dedup.len());
        // CPU tensors never take a kernel, whatever the mask says
        let x = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
        assert!(!applies(Kernel::LayerNorm, &x));
    }
}
