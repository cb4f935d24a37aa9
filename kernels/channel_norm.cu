// RMS norm over the channel axis of frame-major video tensors (the Wan VAEs' RMS_norm), with an
// optional SiLU: x, y [N, C, P] (N = batch·frames, P = H·W positions), scale [C] f32 (√C·γ):
//   y[n, c, p] = act(x[n, c, p] / max(‖x[n, :, p]‖₂, 1e-12) · scale[c]),  act = SiLU or identity.
// One thread per position (n, p): the channel loop strides by P, so a warp reads 32 adjacent
// positions of one channel (coalesced). f32 statistics and math, one rounding at the store.
#include <cuda_bf16.h>
#include <stdint.h>

#include "convert.cuh"

namespace {

template <typename T>
__device__ __forceinline__ void channel_rms_norm(const T* __restrict__ x, const float* __restrict__ scale,
                                                 T* __restrict__ y, uint32_t c, uint64_t p, uint64_t positions,
                                                 uint32_t silu) {
  const uint64_t i = (uint64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= positions) return;
  const uint64_t base = (i / p) * c * p + i % p;
  float ss = 0.f;
  for (uint32_t k = 0; k < c; ++k) {
    const float v = to_f(x[base + k * p]);
    ss += v * v;
  }
  const float inv = 1.f / fmaxf(sqrtf(ss), 1e-12f);
  for (uint32_t k = 0; k < c; ++k) {
    float v = to_f(x[base + k * p]) * inv * scale[k];
    if (silu) v = v / (1.f + __expf(-v));
    y[base + k * p] = from_f<T>(v);
  }
}

}  // namespace

extern "C" __global__ void channel_rms_norm_f32(const float* x, const float* scale, float* y, uint32_t c, uint64_t p,
                                                uint64_t positions, uint32_t silu) {
  channel_rms_norm(x, scale, y, c, p, positions, silu);
}

extern "C" __global__ void channel_rms_norm_bf16(const __nv_bfloat16* x, const float* scale, __nv_bfloat16* y,
                                                 uint32_t c, uint64_t p, uint64_t positions, uint32_t silu) {
  channel_rms_norm(x, scale, y, c, p, positions, silu);
}
