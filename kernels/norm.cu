// Row norms with f32 statistics, one block of 128 threads per row, the row held in registers
// (D <= 128 * MAX_PER_THREAD = 4096).
//
// layer_norm_*: y = LN(x) [· w + b] [· (1 + scale_g) + shift_g], LN(x) = (x − mean)/sqrt(var + eps)
//   (biased variance, two-pass), all in f32, one rounding at the store. x, y contiguous [rows, D];
//   w, b [D]; the modulation rows: row r uses group g = r / rows_per_group and reads
//   shift[g * mod_ld + d], scale[g * mod_ld + d] (a per-frame / per-group AdaLN row).
//   flags: bit 0 affine (w, b), bit 1 modulation (shift, scale).
// rms_norm_*: y = x · (mean(x²) + eps)^(−1/2) · w, f32 inside; x, y [rows, D], w [D] (f32 or T).
#include <cuda_bf16.h>
#include <stdint.h>

#include "convert.cuh"

namespace {

constexpr int THREADS = 128;
constexpr int MAX_PER_THREAD = 32;

__device__ __forceinline__ float block_sum(float v, float* red) {
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) v += __shfl_xor_sync(0xffffffff, v, o);
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  __syncthreads();  // `red` may still be read from the previous reduction
  if (lane == 0) red[warp] = v;
  __syncthreads();
  float s = 0.f;
#pragma unroll
  for (int w = 0; w < THREADS / 32; ++w) s += red[w];
  return s;
}

template <typename T, typename O = T>
__device__ __forceinline__ void layer_norm_row(const T* __restrict__ x, O* __restrict__ y, const T* __restrict__ w,
                                               const T* __restrict__ b, const T* __restrict__ shift,
                                               const T* __restrict__ scale, uint32_t d, uint32_t rows_per_group,
                                               uint64_t mod_ld, uint32_t flags, float eps) {
  __shared__ float red[THREADS / 32];
  const uint64_t row = blockIdx.x;
  const T* xr = x + row * d;
  float v[MAX_PER_THREAD];
  float s = 0.f;
#pragma unroll
  for (int i = 0; i < MAX_PER_THREAD; ++i) {
    const uint32_t c = threadIdx.x + i * THREADS;
    v[i] = c < d ? to_f(xr[c]) : 0.f;
    s += v[i];
  }
  const float mean = block_sum(s, red) / (float)d;
  float ss = 0.f;
#pragma unroll
  for (int i = 0; i < MAX_PER_THREAD; ++i) {
    const uint32_t c = threadIdx.x + i * THREADS;
    if (c < d) {
      v[i] -= mean;
      ss += v[i] * v[i];
    }
  }
  const float var = block_sum(ss, red) / (float)d;
  const float denom = sqrtf(var + eps);
  const uint64_t grp = row / rows_per_group;
  const T* sh = shift + grp * mod_ld;
  const T* sc = scale + grp * mod_ld;
  O* yr = y + row * d;
#pragma unroll
  for (int i = 0; i < MAX_PER_THREAD; ++i) {
    const uint32_t c = threadIdx.x + i * THREADS;
    if (c < d) {
      float o = v[i] / denom;
      if (flags & 1u) o = o * to_f(w[c]) + to_f(b[c]);
      if (flags & 2u) o = o * (1.f + to_f(sc[c])) + to_f(sh[c]);
      yr[c] = from_f<O>(o);
    }
  }
}

template <typename T, typename W>
__device__ __forceinline__ void rms_norm_row(const T* __restrict__ x, T* __restrict__ y, const W* __restrict__ w,
                                             uint32_t d, float eps) {
  __shared__ float red[THREADS / 32];
  const uint64_t row = blockIdx.x;
  const T* xr = x + row * d;
  float v[MAX_PER_THREAD];
  float ss = 0.f;
#pragma unroll
  for (int i = 0; i < MAX_PER_THREAD; ++i) {
    const uint32_t c = threadIdx.x + i * THREADS;
    v[i] = c < d ? to_f(xr[c]) : 0.f;
    ss += v[i] * v[i];
  }
  const float r = rsqrtf(block_sum(ss, red) / (float)d + eps);
  T* yr = y + row * d;
#pragma unroll
  for (int i = 0; i < MAX_PER_THREAD; ++i) {
    const uint32_t c = threadIdx.x + i * THREADS;
    if (c < d) yr[c] = from_f<T>(v[i] * r * to_f(w[c]));
  }
}

// Many short rows (D <= 256, e.g. per-head q/k norms of 128): one warp per row.
template <typename T, typename W>
__device__ __forceinline__ void rms_norm_rows_warp(const T* __restrict__ x, T* __restrict__ y, const W* __restrict__ w,
                                                   uint64_t rows, uint32_t d, float eps) {
  const uint64_t row = (uint64_t)blockIdx.x * (THREADS / 32) + threadIdx.x / 32;
  const int lane = threadIdx.x % 32;
  if (row >= rows) return;
  const T* xr = x + row * d;
  float v[8];
  float ss = 0.f;
#pragma unroll
  for (int i = 0; i < 8; ++i) {
    const uint32_t c = lane + i * 32;
    v[i] = c < d ? to_f(xr[c]) : 0.f;
    ss += v[i] * v[i];
  }
#pragma unroll
  for (int o = 16; o > 0; o >>= 1) ss += __shfl_xor_sync(0xffffffff, ss, o);
  const float r = rsqrtf(ss / (float)d + eps);
  T* yr = y + row * d;
#pragma unroll
  for (int i = 0; i < 8; ++i) {
    const uint32_t c = lane + i * 32;
    if (c < d) yr[c] = from_f<T>(v[i] * r * to_f(w[c]));
  }
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// Vectorized variants (`*_v8`): each thread owns runs of 8 consecutive channels, read and written
// 16 bytes at a time (bf16) or 2 × 16 bytes (f32), so a row costs D/8 memory instructions instead
// of D. They need D % 8 == 0 and 16-byte aligned rows, weights and modulation rows (checked by
// the launcher, which otherwise takes the scalar kernels above). Same math, same rounding.
namespace {
constexpr int V8_MAX_RUNS = MAX_PER_THREAD / 8;  // D <= 128 * 8 * 4 = 4096

__device__ __forceinline__ void load8(const float* __restrict__ p, float* v) {
  const float4 a = *reinterpret_cast<const float4*>(p), b = *reinterpret_cast<const float4*>(p + 4);
  v[0] = a.x, v[1] = a.y, v[2] = a.z, v[3] = a.w, v[4] = b.x, v[5] = b.y, v[6] = b.z, v[7] = b.w;
}
__device__ __forceinline__ void load8(const __nv_bfloat16* __restrict__ p, float* v) {
  const uint4 u = *reinterpret_cast<const uint4*>(p);
  const __nv_bfloat162* h = reinterpret_cast<const __nv_bfloat162*>(&u);
#pragma unroll
  for (int k = 0; k < 4; ++k) {
    const float2 f = __bfloat1622float2(h[k]);
    v[2 * k] = f.x, v[2 * k + 1] = f.y;
  }
}
__device__ __forceinline__ void store8(float* __restrict__ p, const float* v) {
  *reinterpret_cast<float4*>(p) = make_float4(v[0], v[1], v[2], v[3]);
  *reinterpret_cast<float4*>(p + 4) = make_float4(v[4], v[5], v[6], v[7]);
}
__device__ __forceinline__ void store8(__nv_bfloat16* __restrict__ p, const float* v) {
  uint4 u;
  __nv_bfloat162* h = reinterpret_cast<__nv_bfloat162*>(&u);
#pragma unroll
  for (int k = 0; k < 4; ++k) h[k] = __floats2bfloat162_rn(v[2 * k], v[2 * k + 1]);
  *reinterpret_cast<uint4*>(p) = u;
}

template <typename T, typename O>
__device__ __forceinline__ void layer_norm_row_v8(const T* __restrict__ x, O* __restrict__ y, const T* __restrict__ w,
                                                  const T* __restrict__ b, const T* __restrict__ shift,
                                                  const T* __restrict__ scale, uint32_t d, uint32_t rows_per_group,
                                                  uint64_t mod_ld, uint32_t flags, float eps) {
  __shared__ float red[THREADS / 32];
  const uint64_t row = blockIdx.x;
  const uint32_t runs = d / 8;
  const T* xr = x + row * d;
  float v[V8_MAX_RUNS][8];
  float s = 0.f;
#pragma unroll
  for (int i = 0; i < V8_MAX_RUNS; ++i) {
    const uint32_t r = threadIdx.x + i * THREADS;
    if (r < runs) {
      load8(xr + r * 8, v[i]);
#pragma unroll
      for (int e = 0; e < 8; ++e) s += v[i][e];
    }
  }
  const float mean = block_sum(s, red) / (float)d;
  float ss = 0.f;
#pragma unroll
  for (int i = 0; i < V8_MAX_RUNS; ++i) {
    if (threadIdx.x + i * THREADS < runs) {
#pragma unroll
      for (int e = 0; e < 8; ++e) {
        v[i][e] -= mean;
        ss += v[i][e] * v[i][e];
      }
    }
  }
  const float denom = sqrtf(block_sum(ss, red) / (float)d + eps);
  const uint64_t grp = row / rows_per_group;
  O* yr = y + row * d;
#pragma unroll
  for (int i = 0; i < V8_MAX_RUNS; ++i) {
    const uint32_t r = threadIdx.x + i * THREADS;
    if (r >= runs) continue;
    float o[8], p[8], q[8];
#pragma unroll
    for (int e = 0; e < 8; ++e) o[e] = v[i][e] / denom;
    if (flags & 1u) {
      load8(w + r * 8, p);
      load8(b + r * 8, q);
#pragma unroll
      for (int e = 0; e < 8; ++e) o[e] = o[e] * p[e] + q[e];
    }
    if (flags & 2u) {
      load8(scale + grp * mod_ld + r * 8, p);
      load8(shift + grp * mod_ld + r * 8, q);
#pragma unroll
      for (int e = 0; e < 8; ++e) o[e] = o[e] * (1.f + p[e]) + q[e];
    }
    store8(yr + r * 8, o);
  }
}
}  // namespace

#define LN_ENTRY(NAME, T, O)                                                                                      \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                           \
      NAME(const T* x, O* y, const T* w, const T* b, const T* shift, const T* scale, uint32_t d,                  \
           uint32_t rows_per_group, uint64_t mod_ld, uint32_t flags, float eps) {                                 \
    layer_norm_row<T, O>(x, y, w, b, shift, scale, d, rows_per_group, mod_ld, flags, eps);                        \
  }                                                                                                               \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                           \
      NAME##_v8(const T* x, O* y, const T* w, const T* b, const T* shift, const T* scale, uint32_t d,             \
                uint32_t rows_per_group, uint64_t mod_ld, uint32_t flags, float eps) {                            \
    layer_norm_row_v8<T, O>(x, y, w, b, shift, scale, d, rows_per_group, mod_ld, flags, eps);                     \
  }
LN_ENTRY(layer_norm_f32, float, float)
LN_ENTRY(layer_norm_bf16, __nv_bfloat16, __nv_bfloat16)
// f32 statistics and stream, bf16 result: the input of the next bf16 GEMM without a cast
LN_ENTRY(layer_norm_f32_to_bf16, float, __nv_bfloat16)

#define RMS_ENTRY(NAME, T, W)                                                                                     \
  extern "C" __global__ void __launch_bounds__(THREADS) NAME(const T* x, T* y, const W* w, uint32_t d, float eps) { \
    rms_norm_row<T, W>(x, y, w, d, eps);                                                                          \
  }                                                                                                               \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                           \
      NAME##_warp(const T* x, T* y, const W* w, uint64_t rows, uint32_t d, float eps) {                           \
    rms_norm_rows_warp<T, W>(x, y, w, rows, d, eps);                                                              \
  }
RMS_ENTRY(rms_norm_f32_f32, float, float)
RMS_ENTRY(rms_norm_bf16_f32, __nv_bfloat16, float)
RMS_ENTRY(rms_norm_bf16_bf16, __nv_bfloat16, __nv_bfloat16)

// ---------------------------------------------------------------------------------------------
// qk_norm_rope_*: the q/k path of the DiT attentions in one pass over a projection output
// x [rows = B·N, H·d] (rows x_ld elements apart: a column block of a fused q/k/v output when
// x_ld > H·d): RMSNorm per head (w [d]) or across all heads (w [H·d]), then
// optionally RoPE with f32 tables cos/sin [N, d/2] (rope 1 = halves: j with j + d/2, 2 =
// interleaved: 2j with 2j + 1), f32 inside, one rounding. y has x's layout [B, N, H, d]: the
// caller views it as heads [B, H, N, d] without a copy (y is contiguous, whatever x_ld).
// One block of 4 warps per token row; warp w owns heads w, w + 4, …; each lane owns d/32
// consecutive channels of a head (d ∈ {32, 64, 128, 256}, H ≤ 32).
namespace {
constexpr int QK_MAX_HEADS_PER_WARP = 8;
constexpr int QK_MAX_E = 8;

template <typename T, typename W>
__device__ __forceinline__ void qk_norm_rope_row(const T* __restrict__ x, T* __restrict__ y, const W* __restrict__ w,
                                                 const float* __restrict__ cos_t, const float* __restrict__ sin_t,
                                                 uint64_t x_ld, uint32_t n_tokens, uint32_t heads, uint32_t d,
                                                 uint32_t full_width, uint32_t rope, float eps) {
  __shared__ float red[THREADS / 32];
  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const uint64_t row = blockIdx.x;
  const uint32_t tok = (uint32_t)(row % n_tokens);
  const uint32_t e_per = d / 32;
  const uint64_t base = row * (uint64_t)heads * d, x_base = row * x_ld;
  float v[QK_MAX_HEADS_PER_WARP][QK_MAX_E];
  float ss[QK_MAX_HEADS_PER_WARP];
  float tot = 0.f;
#pragma unroll
  for (int hh = 0; hh < QK_MAX_HEADS_PER_WARP; ++hh) {
    const uint32_t head = warp + 4 * hh;
    ss[hh] = 0.f;
#pragma unroll
    for (int e = 0; e < QK_MAX_E; ++e) {
      float a = 0.f;
      if (head < heads && (uint32_t)e < e_per) a = to_f(x[x_base + head * d + lane * e_per + e]);
      v[hh][e] = a;
      ss[hh] += a * a;
    }
#pragma unroll
    for (int o = 16; o > 0; o >>= 1) ss[hh] += __shfl_xor_sync(0xffffffff, ss[hh], o);
    tot += ss[hh];
  }
  float r_all = 0.f;
  // every lane of a warp holds the warp's (already reduced) total: count it once
  if (full_width) r_all = rsqrtf(block_sum(lane == 0 ? tot : 0.f, red) / (float)(heads * d) + eps);
  const uint32_t half = d / 2;
#pragma unroll
  for (int hh = 0; hh < QK_MAX_HEADS_PER_WARP; ++hh) {
    const uint32_t head = warp + 4 * hh;
    if (head >= heads) continue;  // warp-uniform
    const float r = full_width ? r_all : rsqrtf(ss[hh] / (float)d + eps);
#pragma unroll
    for (int e = 0; e < QK_MAX_E; ++e) {
      if ((uint32_t)e < e_per) {
        const uint32_t c = lane * e_per + e;
        v[hh][e] = v[hh][e] * r * to_f(w[full_width ? head * d + c : c]);
      }
    }
    if (rope == 1) {
      // partner of channel c is c ± d/2, held by lane ^ 16 at the same e
#pragma unroll
      for (int e = 0; e < QK_MAX_E; ++e) {
        const float p = __shfl_xor_sync(0xffffffff, v[hh][e], 16);
        if ((uint32_t)e < e_per) {
          const uint32_t c = lane * e_per + e;
          const uint32_t j = c % half;
          const float cs = cos_t[(uint64_t)tok * half + j], sn = sin_t[(uint64_t)tok * half + j];
          v[hh][e] = c < half ? v[hh][e] * cs - p * sn : p * sn + v[hh][e] * cs;
        }
      }
    } else if (rope == 2) {
      if (e_per >= 2) {
#pragma unroll
        for (int e = 0; e + 1 < QK_MAX_E; e += 2) {
          if ((uint32_t)e < e_per) {
            const uint32_t j = (lane * e_per + e) / 2;
            const float cs = cos_t[(uint64_t)tok * half + j], sn = sin_t[(uint64_t)tok * half + j];
            const float a = v[hh][e], b = v[hh][e + 1];
            v[hh][e] = a * cs - b * sn;
            v[hh][e + 1] = a * sn + b * cs;
          }
        }
      } else {
        // d = 32: the pair (2j, 2j+1) spans lanes (2j, 2j+1)
        const float p = __shfl_xor_sync(0xffffffff, v[hh][0], 1);
        const uint32_t j = lane / 2;
        const float cs = cos_t[(uint64_t)tok * half + j], sn = sin_t[(uint64_t)tok * half + j];
        v[hh][0] = (lane & 1) ? p * sn + v[hh][0] * cs : v[hh][0] * cs - p * sn;
      }
    }
#pragma unroll
    for (int e = 0; e < QK_MAX_E; ++e) {
      if ((uint32_t)e < e_per) y[base + head * d + lane * e_per + e] = from_f<T>(v[hh][e]);
    }
  }
}
}  // namespace

// qk_norm_rope_*_v8: the same computation with each thread owning runs of 8 consecutive channels
// (d/8 consecutive lanes per head; RMS per head by a shuffle over those lanes, halves-RoPE
// partners L/2 lanes apart, interleaved pairs inside a run). Needs H·d <= 4096 and 16-byte
// aligned x rows, w and tables (checked by the launcher).
namespace {
template <typename T, typename W>
__device__ __forceinline__ void qk_norm_rope_row_v8(const T* __restrict__ x, T* __restrict__ y,
                                                    const W* __restrict__ w, const float* __restrict__ cos_t,
                                                    const float* __restrict__ sin_t, uint64_t x_ld,
                                                    uint32_t n_tokens, uint32_t heads, uint32_t d,
                                                    uint32_t full_width, uint32_t rope, float eps) {
  __shared__ float red[THREADS / 32];
  const uint64_t row = blockIdx.x;
  const uint32_t tok = (uint32_t)(row % n_tokens);
  const uint32_t lanes = d / 8, runs = heads * lanes, half = d / 2;
  const uint64_t base = row * (uint64_t)heads * d, x_base = row * x_ld;
  float v[V8_MAX_RUNS][8];
  float ss[V8_MAX_RUNS];
  float tot = 0.f;
#pragma unroll
  for (int i = 0; i < V8_MAX_RUNS; ++i) {
    const uint32_t r = threadIdx.x + i * THREADS;
    ss[i] = 0.f;
    if (r < runs) {
      load8(x + x_base + r * 8, v[i]);
#pragma unroll
      for (int e = 0; e < 8; ++e) ss[i] += v[i][e] * v[i][e];
    } else {
#pragma unroll
      for (int e = 0; e < 8; ++e) v[i][e] = 0.f;
    }
    tot += ss[i];
  }
  float r_all = 0.f;
  if (full_width) r_all = rsqrtf(block_sum(tot, red) / (float)(heads * d) + eps);
#pragma unroll
  for (int i = 0; i < V8_MAX_RUNS; ++i) {
    const uint32_t r = threadIdx.x + i * THREADS;
    const bool active = r < runs;
    float hs = ss[i];  // every lane takes part in the shuffles, active or not
    for (uint32_t o = lanes / 2; o > 0; o >>= 1) hs += __shfl_xor_sync(0xffffffff, hs, o);
    const uint32_t head = r / lanes, cb = (r % lanes) * 8;
    const float rn = full_width ? r_all : rsqrtf(hs / (float)d + eps);
    float wv[8] = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
    if (active) load8(w + (full_width ? head * d + cb : cb), wv);
#pragma unroll
    for (int e = 0; e < 8; ++e) v[i][e] = v[i][e] * rn * wv[e];
    if (rope == 1) {
      float p[8];
#pragma unroll
      for (int e = 0; e < 8; ++e) p[e] = __shfl_xor_sync(0xffffffff, v[i][e], lanes / 2);
      if (active) {
        float cs[8], sn[8];
        const uint64_t t0 = (uint64_t)tok * half + cb % half;
        load8(cos_t + t0, cs);
        load8(sin_t + t0, sn);
        const bool lower = cb < half;
#pragma unroll
        for (int e = 0; e < 8; ++e) v[i][e] = lower ? v[i][e] * cs[e] - p[e] * sn[e] : p[e] * sn[e] + v[i][e] * cs[e];
      }
    } else if (rope == 2 && active) {
      const uint64_t t0 = (uint64_t)tok * half + cb / 2;
      const float4 c4 = *reinterpret_cast<const float4*>(cos_t + t0), s4 = *reinterpret_cast<const float4*>(sin_t + t0);
      const float cs[4] = {c4.x, c4.y, c4.z, c4.w}, sn[4] = {s4.x, s4.y, s4.z, s4.w};
#pragma unroll
      for (int k = 0; k < 4; ++k) {
        const float a = v[i][2 * k], b = v[i][2 * k + 1];
        v[i][2 * k] = a * cs[k] - b * sn[k];
        v[i][2 * k + 1] = a * sn[k] + b * cs[k];
      }
    }
    if (active) store8(y + base + r * 8, v[i]);
  }
}
}  // namespace

#define QK_ENTRY(NAME, T, W)                                                                                       \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                            \
      NAME(const T* x, T* y, const W* w, const float* cos_t, const float* sin_t, uint64_t x_ld, uint32_t n_tokens,  \
           uint32_t heads, uint32_t d, uint32_t full_width, uint32_t rope, float eps) {                            \
    qk_norm_rope_row<T, W>(x, y, w, cos_t, sin_t, x_ld, n_tokens, heads, d, full_width, rope, eps);                \
  }                                                                                                                \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                            \
      NAME##_v8(const T* x, T* y, const W* w, const float* cos_t, const float* sin_t, uint64_t x_ld,                \
                uint32_t n_tokens, uint32_t heads, uint32_t d, uint32_t full_width, uint32_t rope, float eps) {    \
    qk_norm_rope_row_v8<T, W>(x, y, w, cos_t, sin_t, x_ld, n_tokens, heads, d, full_width, rope, eps);             \
  }
QK_ENTRY(qk_norm_rope_f32_f32, float, float)
QK_ENTRY(qk_norm_rope_bf16_f32, __nv_bfloat16, float)
QK_ENTRY(qk_norm_rope_bf16_bf16, __nv_bfloat16, __nv_bfloat16)
