// Fused elementwise ops over row-major [rows, D] tensors with per-group rows broadcast over
// tokens (f32 math, one rounding at the store):
//   modulate_*:   y = x · (1 + scale_g) + shift_g
//   gated_add_*:  y = h + gate_g · v
//   bias_act_*:   y = act(x + bias)       act: 0 none, 1 GELU (erf), 2 GELU (tanh), 3 SiLU
//   act_*, add_f32_bf16: flat, 8 elements per thread (see below)
// Row r belongs to group g = r / rows_per_group; a group row is read at `p + g * mod_ld + d`.
// Launch: grid (rows, ceil(D / blockDim.x)).
// rope_*: RoPE of x [BH, N, d] (contiguous) with f32 cos/sin tables [N, d/2]; pairing 0 = halves
//   (channel j with j + d/2), 1 = interleaved (2j with 2j + 1); f32 math, output in x's dtype.
// softmax_*: probs = softmax(logits · scale + mask) over rows of length nk, f32 inside; mask f32
//   [nq, nk] (row r uses mask row r % nq), optional.
#include <cuda_bf16.h>
#include <stdint.h>

#include "convert.cuh"

namespace {

__device__ __forceinline__ float act_f(float x, uint32_t act) {
  switch (act) {
    case 1:
      return 0.5f * x * (1.f + erff(x * 0.70710678118654752f));
    case 2: {
      const float c = 0.7978845608028654f;  // sqrt(2/pi)
      return 0.5f * x * (1.f + tanhf(c * (x + 0.044715f * x * x * x)));
    }
    case 3:
      return x / (1.f + expf(-x));
    default:
      return x;
  }
}

// Grid: x = row, y = column block of blockDim.x columns (no per-element index division).
template <typename T>
__device__ __forceinline__ void modulate(const T* __restrict__ x, const T* __restrict__ shift,
                                         const T* __restrict__ scale, T* __restrict__ y, uint32_t d,
                                         uint32_t rows_per_group, uint64_t mod_ld) {
  const uint32_t c = blockIdx.y * blockDim.x + threadIdx.x;
  if (c >= d) return;
  const uint64_t i = (uint64_t)blockIdx.x * d + c;
  const uint64_t m = (uint64_t)(blockIdx.x / rows_per_group) * mod_ld + c;
  y[i] = from_f<T>(to_f(x[i]) * (1.f + to_f(scale[m])) + to_f(shift[m]));
}

template <typename T, typename V = T>
__device__ __forceinline__ void gated_add(const T* __restrict__ h, const T* __restrict__ gate, const V* __restrict__ v,
                                          T* __restrict__ y, uint32_t d, uint32_t rows_per_group, uint64_t mod_ld) {
  const uint32_t c = blockIdx.y * blockDim.x + threadIdx.x;
  if (c >= d) return;
  const uint64_t i = (uint64_t)blockIdx.x * d + c;
  const uint64_t m = (uint64_t)(blockIdx.x / rows_per_group) * mod_ld + c;
  y[i] = from_f<T>(fmaf(to_f(gate[m]), to_f(v[i]), to_f(h[i])));
}

template <typename T>
__device__ __forceinline__ void bias_act(const T* __restrict__ x, const T* __restrict__ bias, T* __restrict__ y,
                                         uint32_t d, uint32_t act) {
  const uint32_t c = blockIdx.y * blockDim.x + threadIdx.x;
  if (c >= d) return;
  const uint64_t i = (uint64_t)blockIdx.x * d + c;
  y[i] = from_f<T>(act_f(to_f(x[i]) + to_f(bias[c]), act));
}

// Grid: x = (bh, token) row, y = block of pairs.
template <typename T>
__device__ __forceinline__ void rope(const T* __restrict__ x, const float* __restrict__ cos_t,
                                     const float* __restrict__ sin_t, T* __restrict__ y, uint32_t n, uint32_t d,
                                     uint32_t pairing) {
  const uint32_t half = d / 2;
  const uint32_t j = blockIdx.y * blockDim.x + threadIdx.x;
  if (j >= half) return;
  const uint32_t tok = blockIdx.x % n;
  const float c = cos_t[(uint64_t)tok * half + j], s = sin_t[(uint64_t)tok * half + j];
  const uint64_t base = (uint64_t)blockIdx.x * d;
  const uint64_t i0 = base + (pairing ? 2 * j : j), i1 = base + (pairing ? 2 * j + 1 : j + half);
  const float a = to_f(x[i0]), b = to_f(x[i1]);
  y[i0] = from_f<T>(a * c - b * s);
  y[i1] = from_f<T>(a * s + b * c);
}

constexpr int SM_THREADS = 256;

__device__ __forceinline__ float block_reduce(float v, float* red, bool is_max) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) {
    const float w = __shfl_xor_sync(0xffffffff, v, o);
    v = is_max ? fmaxf(v, w) : v + w;
  }
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  __syncthreads();
  if (lane == 0) red[warp] = v;
  __syncthreads();
  float r = red[0];
#pragma unroll
  for (int w = 1; w < SM_THREADS / 32; ++w) r = is_max ? fmaxf(r, red[w]) : r + red[w];
  return r;
}

template <typename T>
__device__ __forceinline__ void softmax_row(const T* __restrict__ x, const float* __restrict__ mask, T* __restrict__ y,
                                            uint32_t nk, uint32_t nq, int has_mask, float scale) {
  __shared__ float red[SM_THREADS / 32];
  const uint64_t row = blockIdx.x;
  const T* xr = x + row * nk;
  const float* mr = has_mask ? mask + (row % nq) * (uint64_t)nk : nullptr;
  const float neg_inf = -__int_as_float(0x7f800000);
  float mx = neg_inf;
  for (uint32_t c = threadIdx.x; c < nk; c += SM_THREADS) {
    const float s = to_f(xr[c]) * scale + (mr ? mr[c] : 0.f);
    mx = fmaxf(mx, s);
  }
  mx = block_reduce(mx, red, true);
  float sum = 0.f;
  for (uint32_t c = threadIdx.x; c < nk; c += SM_THREADS) {
    const float s = to_f(xr[c]) * scale + (mr ? mr[c] : 0.f);
    sum += expf(s - mx);
  }
  sum = block_reduce(sum, red, false);
  const float inv = 1.f / sum;
  T* yr = y + row * nk;
  for (uint32_t c = threadIdx.x; c < nk; c += SM_THREADS) {
    const float s = to_f(xr[c]) * scale + (mr ? mr[c] : 0.f);
    yr[c] = from_f<T>(expf(s - mx) * inv);
  }
}

}  // namespace

#define EW_ENTRIES(SUF, T)                                                                                          \
  extern "C" __global__ void modulate_##SUF(const T* x, const T* shift, const T* scale, T* y, uint32_t d,         \
                                            uint32_t rows_per_group, uint64_t mod_ld) {                             \
    modulate<T>(x, shift, scale, y, d, rows_per_group, mod_ld);                                                     \
  }                                                                                                                 \
  extern "C" __global__ void gated_add_##SUF(const T* h, const T* gate, const T* v, T* y, uint32_t d,               \
                                             uint32_t rows_per_group, uint64_t mod_ld) {                            \
    gated_add<T>(h, gate, v, y, d, rows_per_group, mod_ld);                                                         \
  }                                                                                                                 \
  extern "C" __global__ void bias_act_##SUF(const T* x, const T* bias, T* y, uint32_t d, uint32_t act) {            \
    bias_act<T>(x, bias, y, d, act);                                                                                \
  }                                                                                                                 \
  extern "C" __global__ void rope_##SUF(const T* x, const float* cos_t, const float* sin_t, T* y, uint32_t n,       \
                                        uint32_t d, uint32_t pairing) {                                             \
    rope<T>(x, cos_t, sin_t, y, n, d, pairing);                                                                     \
  }                                                                                                                 \
  extern "C" __global__ void __launch_bounds__(SM_THREADS)                                                          \
      softmax_##SUF(const T* x, const float* mask, T* y, uint32_t nk, uint32_t nq, int has_mask, float scale) {     \
    softmax_row<T>(x, mask, y, nk, nq, has_mask, scale);                                                            \
  }

EW_ENTRIES(f32, float)
EW_ENTRIES(bf16, __nv_bfloat16)

// f32 residual stream and gate, bf16 sub-layer output (the GEMM result, no cast kernel)
extern "C" __global__ void gated_add_f32_bf16(const float* h, const float* gate, const __nv_bfloat16* v, float* y,
                                              uint32_t d, uint32_t rows_per_group, uint64_t mod_ld) {
  gated_add<float, __nv_bfloat16>(h, gate, v, y, d, rows_per_group, mod_ld);
}

namespace {
// 8 consecutive elements as f32: one 16-byte load for bf16, two for f32 (16-byte aligned)
__device__ __forceinline__ void load8f(const float* p, float* v) {
  *reinterpret_cast<float4*>(v) = *reinterpret_cast<const float4*>(p);
  *reinterpret_cast<float4*>(v + 4) = *reinterpret_cast<const float4*>(p + 4);
}
__device__ __forceinline__ void load8f(const __nv_bfloat16* p, float* v) {
  __nv_bfloat16 b[8];
  *reinterpret_cast<uint4*>(b) = *reinterpret_cast<const uint4*>(p);
#pragma unroll
  for (int e = 0; e < 8; ++e) v[e] = __bfloat162float(b[e]);
}
__device__ __forceinline__ void store8f(float* p, const float* v) {
  *reinterpret_cast<float4*>(p) = *reinterpret_cast<const float4*>(v);
  *reinterpret_cast<float4*>(p + 4) = *reinterpret_cast<const float4*>(v + 4);
}
__device__ __forceinline__ void store8f(__nv_bfloat16* p, const float* v) {
  __nv_bfloat16 b[8];
#pragma unroll
  for (int e = 0; e < 8; ++e) b[e] = __float2bfloat16_rn(v[e]);
  *reinterpret_cast<uint4*>(p) = *reinterpret_cast<const uint4*>(b);
}

// gated_add with 8 consecutive columns per thread, the same fmaf per element (bit-identical to
// gated_add). Needs d and mod_ld multiples of 8 and h, gate, v 16-byte aligned (checked by the
// caller). Grid: x = row, y = block of blockDim.x · 8 columns.
template <typename T, typename V>
__device__ __forceinline__ void gated_add8(const T* __restrict__ h, const T* __restrict__ gate,
                                           const V* __restrict__ v, T* __restrict__ y, uint32_t d,
                                           uint32_t rows_per_group, uint64_t mod_ld) {
  const uint32_t c = (blockIdx.y * blockDim.x + threadIdx.x) * 8;
  if (c >= d) return;
  const uint64_t i = (uint64_t)blockIdx.x * d + c;
  const uint64_t m = (uint64_t)(blockIdx.x / rows_per_group) * mod_ld + c;
  float a[8], g[8], b[8];
  load8f(h + i, a);
  load8f(gate + m, g);
  load8f(v + i, b);
#pragma unroll
  for (int e = 0; e < 8; ++e) a[e] = fmaf(g[e], b[e], a[e]);
  store8f(y + i, a);
}
}  // namespace

#define GATED_ADD8(NAME, T, V)                                                                                  \
  extern "C" __global__ void NAME(const T* h, const T* gate, const V* v, T* y, uint32_t d,                      \
                                  uint32_t rows_per_group, uint64_t mod_ld) {                                   \
    gated_add8<T, V>(h, gate, v, y, d, rows_per_group, mod_ld);                                                 \
  }
GATED_ADD8(gated_add_f32_v8, float, float)
GATED_ADD8(gated_add_bf16_v8, __nv_bfloat16, __nv_bfloat16)
GATED_ADD8(gated_add_f32_bf16_v8, float, __nv_bfloat16)

// act_*: y = act(x) over n contiguous elements (no bias), 8 per thread (one 16-byte load for
// bf16; a multiple of 8 and 16-byte aligned, checked by the caller).
template <typename T>
__device__ __forceinline__ void act8(const T* __restrict__ x, T* __restrict__ y, uint64_t n, uint32_t act) {
  const uint64_t i = ((uint64_t)blockIdx.x * blockDim.x + threadIdx.x) * 8;
  if (i >= n) return;
  T v[8];
  *reinterpret_cast<uint4*>(v) = *reinterpret_cast<const uint4*>(x + i);
  if (sizeof(T) == 4) *reinterpret_cast<uint4*>(v + 4) = *reinterpret_cast<const uint4*>(x + i + 4);
#pragma unroll
  for (int e = 0; e < 8; ++e) v[e] = from_f<T>(act_f(to_f(v[e]), act));
  *reinterpret_cast<uint4*>(y + i) = *reinterpret_cast<const uint4*>(v);
  if (sizeof(T) == 4) *reinterpret_cast<uint4*>(y + i + 4) = *reinterpret_cast<const uint4*>(v + 4);
}
extern "C" __global__ void act_f32(const float* x, float* y, uint64_t n, uint32_t act) { act8<float>(x, y, n, act); }
extern "C" __global__ void act_bf16(const __nv_bfloat16* x, __nv_bfloat16* y, uint64_t n, uint32_t act) {
  act8<__nv_bfloat16>(x, y, n, act);
}

// add_f32_bf16: y = h + v, f32 stream h, bf16 sub-layer output v (an ungated residual), 8
// elements per thread (n a multiple of 8, 16-byte aligned, checked by the caller).
extern "C" __global__ void add_f32_bf16(const float* h, const __nv_bfloat16* v, float* y, uint64_t n) {
  const uint64_t i = ((uint64_t)blockIdx.x * blockDim.x + threadIdx.x) * 8;
  if (i >= n) return;
  float a[8];
  __nv_bfloat16 b[8];
  *reinterpret_cast<float4*>(a) = *reinterpret_cast<const float4*>(h + i);
  *reinterpret_cast<float4*>(a + 4) = *reinterpret_cast<const float4*>(h + i + 4);
  *reinterpret_cast<uint4*>(b) = *reinterpret_cast<const uint4*>(v + i);
#pragma unroll
  for (int e = 0; e < 8; ++e) a[e] += __bfloat162float(b[e]);
  *reinterpret_cast<float4*>(y + i) = *reinterpret_cast<const float4*>(a);
  *reinterpret_cast<float4*>(y + i + 4) = *reinterpret_cast<const float4*>(a + 4);
}

// Empty kernels that mark where a DiT span begins and ends in a kernel trace
// (`WAMACHINE_SPAN_MARKERS=1`, read by benches/gpu/kprof.py --spans).
extern "C" __global__ void dit_span_begin() {}
extern "C" __global__ void dit_span_end() {}

// Keeps the GPU busy for `ns` nanoseconds (one thread): queued in front of a region so that the
// host enqueues the whole region before the GPU reaches it, and events then time the kernels
// without launch gaps (the profiler's "device-bound" mode).
extern "C" __global__ void spin_ns(uint64_t ns) {
  uint64_t t0, t;
  asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t0));
  do {
    __nanosleep(1000);
    asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
  } while (t - t0 < ns);
}
