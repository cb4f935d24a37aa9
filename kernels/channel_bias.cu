// The epilogue of a convolution on frame-major video tensors, in place: y [N, C, P] (P = H·W),
//   y[n, c, p] += bias[c] (+ residual[n, c, p]),
// bias [C] and residual [N, C, P] in y's dtype (residual read only when has_residual). f32 math, one rounding;
// one thread per element (any P).
#include <cuda_bf16.h>
#include <stdint.h>

#include "convert.cuh"

namespace {

template <typename T>
__device__ __forceinline__ void channel_bias_add(T* __restrict__ y, const T* __restrict__ bias,
                                                 const T* __restrict__ residual, uint32_t has_residual, uint32_t c, uint64_t p,
                                                 uint64_t n) {
  const uint64_t i = (uint64_t)blockIdx.x * blockDim.x + threadIdx.x;
  if (i >= n) return;
  float v = to_f(y[i]) + to_f(bias[(i / p) % c]);
  if (has_residual) v += to_f(residual[i]);
  y[i] = from_f<T>(v);
}

}  // namespace

extern "C" __global__ void channel_bias_add_f32(float* y, const float* bias, const float* residual,
                                                uint32_t has_residual, uint32_t c, uint64_t p, uint64_t n) {
  channel_bias_add(y, bias, residual, has_residual, c, p, n);
}

extern "C" __global__ void channel_bias_add_bf16(__nv_bfloat16* y, const __nv_bfloat16* bias,
                                                 const __nv_bfloat16* residual, uint32_t has_residual, uint32_t c,
                                                 uint64_t p, uint64_t n) {
  channel_bias_add(y, bias, residual, has_residual, c, p, n);
}
