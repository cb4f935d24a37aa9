// Fused attention forward (FlashAttention-2 style): O = softmax(Q·Kᵀ·scale + mask)·V per (batch, head).
//
// bf16 Q/K/V/O, f32 accumulation (mma.sync m16n8k16), online softmax in f32 (base-2 exponent).
// Q [B,H,Nq,D], K/V [B,H,Nk,D], each the concatenation along the token axis of up to 3 segments
// (`Segs`: a joint attention reads every expert's q/k/v where it lies, no concatenation copy),
// each segment with arbitrary batch/head/token strides (elements) and the head dim contiguous.
// O is written as [B,Nq,H,D] contiguous, i.e. heads already merged: the caller views it as
// [B,H,Nq,D] through a transpose and `merge_heads` becomes a free reshape.
// Optional additive f32 mask [Nq,Nk] (row stride `mask_ld`), shared by every batch and head.
//
// Tiling: one block of 4 warps per 64 query rows (16 per warp; the wide kernel: 128 rows, 2 × 16
// per warp); K/V tiles of 64 keys in shared memory (XOR-swizzled 16-byte chunks, conflict-free
// ldmatrix), loaded with cp.async so the load of K_{j+1} overlaps P·V_j and the load of V_{j+1}
// overlaps Q·K_{j+1}ᵀ. Rows past Nq/Nk are
// zero-filled and their logits set to −∞. A row whose keys are all masked returns 0.
//
// Split keys (flash-decoding), for grids too small to fill the GPU (Fast-WAM's 32 action
// queries: one query block per head): block x = (query block, split) runs the key tiles
// [split·tps, (split+1)·tps) and writes its normalized partial O_s (f32) and log2-sum-exp
// lse_s = m_s + log2 l_s; `flash_combine` merges them, O = Σ_s 2^(lse_s − M)·O_s / Σ_s 2^(lse_s − M)
// with M = max_s lse_s.
#include <cuda_bf16.h>
#include <stdint.h>

namespace {

constexpr int BM = 64;
constexpr int BN = 64;
constexpr int THREADS = 128;

__device__ __forceinline__ uint32_t smem_addr(const void* p) {
  return static_cast<uint32_t>(__cvta_generic_to_shared(p));
}

__device__ __forceinline__ void cp_async16(uint32_t dst, const void* src, bool valid) {
  const int n = valid ? 16 : 0;
  asm volatile("cp.async.cg.shared.global [%0], [%1], 16, %2;\n" ::"r"(dst), "l"(src), "r"(n));
}
__device__ __forceinline__ void cp_commit() { asm volatile("cp.async.commit_group;\n" ::); }
template <int N>
__device__ __forceinline__ void cp_wait() {
  asm volatile("cp.async.wait_group %0;\n" ::"n"(N));
}

__device__ __forceinline__ void ldsm_x4(uint32_t addr, uint32_t& r0, uint32_t& r1, uint32_t& r2, uint32_t& r3) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.shared.b16 {%0,%1,%2,%3}, [%4];\n"
               : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
               : "r"(addr));
}
__device__ __forceinline__ void ldsm_x4_t(uint32_t addr, uint32_t& r0, uint32_t& r1, uint32_t& r2, uint32_t& r3) {
  asm volatile("ldmatrix.sync.aligned.m8n8.x4.trans.shared.b16 {%0,%1,%2,%3}, [%4];\n"
               : "=r"(r0), "=r"(r1), "=r"(r2), "=r"(r3)
               : "r"(addr));
}

__device__ __forceinline__ void mma_bf16(float* c, const uint32_t* a, uint32_t b0, uint32_t b1) {
  asm volatile(
      "mma.sync.aligned.m16n8k16.row.col.f32.bf16.bf16.f32 {%0,%1,%2,%3}, {%4,%5,%6,%7}, {%8,%9}, "
      "{%0,%1,%2,%3};\n"
      : "+f"(c[0]), "+f"(c[1]), "+f"(c[2]), "+f"(c[3])
      : "r"(a[0]), "r"(a[1]), "r"(a[2]), "r"(a[3]), "r"(b0), "r"(b1));
}

__device__ __forceinline__ float fast_exp2(float x) {
  float y;
  asm("ex2.approx.ftz.f32 %0, %1;\n" : "=f"(y) : "f"(x));
  return y;
}

__device__ __forceinline__ uint32_t pack_bf16(float lo, float hi) {
  __nv_bfloat162 v = __floats2bfloat162_rn(lo, hi);
  return *reinterpret_cast<uint32_t*>(&v);
}

// Element offset of 16-byte chunk `ch` of row `row` in a [rows][D] bf16 tile.
template <int D>
__device__ __forceinline__ int swz(int row, int ch) {
  constexpr int CH = D / 8;
  constexpr int MASK = CH >= 8 ? 7 : CH - 1;
  return row * D + ((ch ^ (row & MASK)) << 3);
}

// One segment of a joint sequence: `n` rows of a [B,H,n,D] tensor at `p` (strides in elements).
struct Seg {
  const __nv_bfloat16* p;
  long long sb, sh, sn;
  int n, pad;
};
// A sequence of up to 3 segments, concatenated (unused ones have n = 0).
struct Segs {
  Seg s[3];
};

__device__ __forceinline__ int seg_rows(const Segs& s) { return s.s[0].n + s.s[1].n + s.s[2].n; }

// The first S segments of one (batch, head), held in registers: row pointers, token strides and
// the cumulative row count at the end of each segment. S = 1 is the plain single-tensor case
// (one compare per row, as before segments); S = 3 serves joint sequences.
template <int S>
struct SegRows {
  const __nv_bfloat16* p[S];
  long long sn[S];
  int end[S];
};

template <int S>
__device__ __forceinline__ SegRows<S> bind_rows(const Segs& s, int b, int h) {
  SegRows<S> r;
  int end = 0;
#pragma unroll
  for (int i = 0; i < S; ++i) {
    r.p[i] = s.s[i].p + b * s.s[i].sb + h * s.s[i].sh;
    r.sn[i] = s.s[i].sn;
    end += s.s[i].n;
    r.end[i] = end;
  }
  return r;
}

// Row `row` of the joint sequence; null past its end.
template <int S>
__device__ __forceinline__ const __nv_bfloat16* seg_row(const SegRows<S>& r, int row) {
  int start = 0;
#pragma unroll
  for (int i = 0; i < S; ++i) {
    if (row < r.end[i]) return r.p[i] + (long long)(row - start) * r.sn[i];
    start = r.end[i];
  }
  return nullptr;
}

// Async load of rows [r0, r0+64) of a joint sequence into a tile (rows past its end: zeros).
template <int D, int S>
__device__ __forceinline__ void load_tile(__nv_bfloat16* tile, const SegRows<S>& g, int r0) {
  constexpr int CH = D / 8;
#pragma unroll
  for (int i = threadIdx.x; i < BM * CH; i += THREADS) {
    const int row = i / CH, ch = i % CH;
    const __nv_bfloat16* r = seg_row<S>(g, r0 + row);
    cp_async16(smem_addr(tile + swz<D>(row, ch)), r ? r + ch * 8 : g.p[0], r != nullptr);
  }
}

// Where a block writes: the final bf16 O, or (SPLIT) the partial O_s and lse_s of its split.
struct Partial {
  float* o;    // [splits, B, H, Nq, D]
  float* lse;  // [splits, B, H, Nq]
  int tiles;   // key tiles per split
  int splits;
};

template <int D, int S, bool SPLIT, int MT>
__device__ __forceinline__ void flash_fwd(const Segs q, const Segs k, const Segs v, const float* __restrict__ mask,
                                          __nv_bfloat16* __restrict__ o, int heads, long long mask_ld, int has_mask,
                                          float scale_log2, const Partial part) {
  constexpr float LOG2E = 1.4426950408889634f;
  const float NEG_INF = -__int_as_float(0x7f800000);
  // MT = 1: Q fragments live in registers, tiles in static shared memory (48 KB for D = 128).
  // MT = 2: 128 query rows per block, each warp 2 × 16 rows, so every K/V fragment read from
  // shared memory feeds two MMAs; Q stays in (dynamic, 64 KB) shared memory and is re-read per
  // key tile (registers would not hold Q, S and O for 32 rows).
  __nv_bfloat16 *sq, *sk, *sv;
  if constexpr (MT == 1) {
    __shared__ __align__(128) __nv_bfloat16 s_q[BM * D];
    __shared__ __align__(128) __nv_bfloat16 s_k[BN * D];
    __shared__ __align__(128) __nv_bfloat16 s_v[BN * D];
    sq = s_q;
    sk = s_k;
    sv = s_v;
  } else {
    extern __shared__ __align__(128) unsigned char flash_dyn_smem[];
    sq = reinterpret_cast<__nv_bfloat16*>(flash_dyn_smem);
    sk = sq + MT * BM * D;
    sv = sk + BN * D;
  }

  const int warp = threadIdx.x / 32, lane = threadIdx.x % 32;
  const int g = lane / 4, t = lane % 4;
  const int split = SPLIT ? blockIdx.x % part.splits : 0;
  const int q0 = (SPLIT ? blockIdx.x / part.splits : blockIdx.x) * (MT * BM);
  const int h = blockIdx.y, b = blockIdx.z;
  const int nq = seg_rows(q), nk = seg_rows(k);
  const SegRows<S> qr = bind_rows<S>(q, b, h), kr = bind_rows<S>(k, b, h), vr = bind_rows<S>(v, b, h);
  const int all_tiles = (nk + BN - 1) / BN;
  const int jb = SPLIT ? split * part.tiles : 0;
  const int je = SPLIT ? min(all_tiles, jb + part.tiles) : all_tiles;

#pragma unroll
  for (int mt = 0; mt < MT; ++mt) load_tile<D, S>(sq + mt * BM * D, qr, q0 + mt * BM);
  load_tile<D, S>(sk, kr, jb * BN);
  cp_commit();
  load_tile<D, S>(sv, vr, jb * BN);
  cp_commit();
  cp_wait<1>();
  __syncthreads();

  // MT = 1: Q fragments of this warp's 16 rows, all D/16 k-steps, kept in registers.
  uint32_t qf[MT == 1 ? D / 16 : 1][4];
  if constexpr (MT == 1) {
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      const int row = warp * 16 + (lane % 16);
      const int ch = kk * 2 + lane / 16;
      ldsm_x4(smem_addr(sq + swz<D>(row, ch)), qf[kk][0], qf[kk][1], qf[kk][2], qf[kk][3]);
    }
  }

  // rows of this warp in sub-tile mt: c0,c1 → qrow0[mt], c2,c3 → qrow0[mt] + 8
  int qrow0[MT];
  float of[MT][D / 8][4];
  float m0[MT], m1[MT], l0[MT], l1[MT];
#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
    qrow0[mt] = q0 + mt * BM + warp * 16 + g;
    m0[mt] = m1[mt] = NEG_INF;
    l0[mt] = l1[mt] = 0.f;
#pragma unroll
    for (int i = 0; i < D / 8; ++i) of[mt][i][0] = of[mt][i][1] = of[mt][i][2] = of[mt][i][3] = 0.f;
  }

  for (int j = jb; j < je; ++j) {
    const int k0 = j * BN;
    // S = Q·K_jᵀ (16 × 64 per warp and sub-tile)
    float sf[MT][BN / 8][4];
#pragma unroll
    for (int mt = 0; mt < MT; ++mt)
#pragma unroll
      for (int i = 0; i < BN / 8; ++i) sf[mt][i][0] = sf[mt][i][1] = sf[mt][i][2] = sf[mt][i][3] = 0.f;
#pragma unroll
    for (int kk = 0; kk < D / 16; ++kk) {
      uint32_t qa[MT][4];
#pragma unroll
      for (int mt = 0; mt < MT; ++mt) {
        if constexpr (MT == 1) {
#pragma unroll
          for (int r = 0; r < 4; ++r) qa[mt][r] = qf[kk][r];
        } else {
          const int row = warp * 16 + (lane % 16);
          const int ch = kk * 2 + lane / 16;
          ldsm_x4(smem_addr(sq + mt * BM * D + swz<D>(row, ch)), qa[mt][0], qa[mt][1], qa[mt][2], qa[mt][3]);
        }
      }
#pragma unroll
      for (int nt = 0; nt < BN / 8; nt += 2) {
        const int row = nt * 8 + (lane % 8) + (lane / 16) * 8;
        const int ch = kk * 2 + ((lane / 8) % 2);
        uint32_t r0, r1, r2, r3;
        ldsm_x4(smem_addr(sk + swz<D>(row, ch)), r0, r1, r2, r3);
#pragma unroll
        for (int mt = 0; mt < MT; ++mt) {
          mma_bf16(sf[mt][nt], qa[mt], r0, r1);
          mma_bf16(sf[mt][nt + 1], qa[mt], r2, r3);
        }
      }
    }
    // scale, mask, running max, P (bf16 A fragments), rescaled O
    uint32_t pa[MT][BN / 16][4];
#pragma unroll
    for (int mt = 0; mt < MT; ++mt) {
      float mx0 = NEG_INF, mx1 = NEG_INF;
#pragma unroll
      for (int nt = 0; nt < BN / 8; ++nt) {
#pragma unroll
        for (int e = 0; e < 4; ++e) {
          const int key = k0 + nt * 8 + 2 * t + (e & 1);
          const int qrow = qrow0[mt] + (e >= 2 ? 8 : 0);
          float s = sf[mt][nt][e] * scale_log2;
          if (key >= nk) {
            s = NEG_INF;
          } else if (has_mask && qrow < nq) {
            s += mask[(long long)qrow * mask_ld + key] * LOG2E;
          }
          sf[mt][nt][e] = s;
        }
        mx0 = fmaxf(mx0, fmaxf(sf[mt][nt][0], sf[mt][nt][1]));
        mx1 = fmaxf(mx1, fmaxf(sf[mt][nt][2], sf[mt][nt][3]));
      }
      mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffff, mx0, 1));
      mx0 = fmaxf(mx0, __shfl_xor_sync(0xffffffff, mx0, 2));
      mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffff, mx1, 1));
      mx1 = fmaxf(mx1, __shfl_xor_sync(0xffffffff, mx1, 2));
      const float mn0 = fmaxf(m0[mt], mx0), mn1 = fmaxf(m1[mt], mx1);
      const float mu0 = mn0 == NEG_INF ? 0.f : mn0, mu1 = mn1 == NEG_INF ? 0.f : mn1;
      const float a0 = fast_exp2(m0[mt] - mu0), a1 = fast_exp2(m1[mt] - mu1);
      m0[mt] = mn0;
      m1[mt] = mn1;
      float ps0 = 0.f, ps1 = 0.f;
#pragma unroll
      for (int nt = 0; nt < BN / 8; ++nt) {
        const float p0 = fast_exp2(sf[mt][nt][0] - mu0), p1 = fast_exp2(sf[mt][nt][1] - mu0);
        const float p2 = fast_exp2(sf[mt][nt][2] - mu1), p3 = fast_exp2(sf[mt][nt][3] - mu1);
        ps0 += p0 + p1;
        ps1 += p2 + p3;
        // C fragment of key tile nt → A fragment of key step nt/2 (registers 0,1 or 2,3)
        pa[mt][nt / 2][(nt % 2) * 2 + 0] = pack_bf16(p0, p1);
        pa[mt][nt / 2][(nt % 2) * 2 + 1] = pack_bf16(p2, p3);
      }
      l0[mt] = l0[mt] * a0 + ps0;
      l1[mt] = l1[mt] * a1 + ps1;
#pragma unroll
      for (int i = 0; i < D / 8; ++i) {
        of[mt][i][0] *= a0;
        of[mt][i][1] *= a0;
        of[mt][i][2] *= a1;
        of[mt][i][3] *= a1;
      }
    }

    cp_wait<0>();  // V_j has landed
    __syncthreads();  // ... and every warp is done with K_j
    if (j + 1 < je) load_tile<D, S>(sk, kr, k0 + BN);
    cp_commit();
    // O += P·V_j
#pragma unroll
    for (int kk = 0; kk < BN / 16; ++kk) {
#pragma unroll
      for (int dt = 0; dt < D / 8; dt += 2) {
        const int row = kk * 16 + (lane % 8) + ((lane / 8) % 2) * 8;
        const int ch = dt + lane / 16;
        uint32_t r0, r1, r2, r3;
        ldsm_x4_t(smem_addr(sv + swz<D>(row, ch)), r0, r1, r2, r3);
#pragma unroll
        for (int mt = 0; mt < MT; ++mt) {
          mma_bf16(of[mt][dt], pa[mt][kk], r0, r1);
          mma_bf16(of[mt][dt + 1], pa[mt][kk], r2, r3);
        }
      }
    }
    __syncthreads();  // every warp is done with V_j
    if (j + 1 < je) load_tile<D, S>(sv, vr, k0 + BN);
    cp_commit();
    cp_wait<1>();  // K_{j+1} has landed
    __syncthreads();
  }

#pragma unroll
  for (int mt = 0; mt < MT; ++mt) {
    float L0 = l0[mt], L1 = l1[mt];
    L0 += __shfl_xor_sync(0xffffffff, L0, 1);
    L0 += __shfl_xor_sync(0xffffffff, L0, 2);
    L1 += __shfl_xor_sync(0xffffffff, L1, 1);
    L1 += __shfl_xor_sync(0xffffffff, L1, 2);
    const float inv0 = L0 > 0.f ? 1.f / L0 : 0.f, inv1 = L1 > 0.f ? 1.f / L1 : 0.f;
    const int r0 = qrow0[mt], r1 = qrow0[mt] + 8;
    if constexpr (SPLIT) {
      // O_s [split, B, H, Nq, D], lse_s [split, B, H, Nq]; a row with no unmasked key: lse = −∞
      const long long row_base = (((long long)split * gridDim.z + b) * heads + h) * nq;
      const float lse0 = L0 > 0.f ? m0[mt] + __log2f(L0) : NEG_INF;
      const float lse1 = L1 > 0.f ? m1[mt] + __log2f(L1) : NEG_INF;
#pragma unroll
      for (int dt = 0; dt < D / 8; ++dt) {
        const int d = dt * 8 + 2 * t;
        if (r0 < nq) {
          *reinterpret_cast<float2*>(part.o + (row_base + r0) * D + d) =
              make_float2(of[mt][dt][0] * inv0, of[mt][dt][1] * inv0);
        }
        if (r1 < nq) {
          *reinterpret_cast<float2*>(part.o + (row_base + r1) * D + d) =
              make_float2(of[mt][dt][2] * inv1, of[mt][dt][3] * inv1);
        }
      }
      if (t == 0) {
        if (r0 < nq) part.lse[row_base + r0] = lse0;
        if (r1 < nq) part.lse[row_base + r1] = lse1;
      }
    } else {
      // O [B, Nq, H, D]
      const long long on = (long long)heads * D;
      __nv_bfloat16* ob = o + (long long)b * nq * on + (long long)h * D;
#pragma unroll
      for (int dt = 0; dt < D / 8; ++dt) {
        const int d = dt * 8 + 2 * t;
        if (r0 < nq) {
          *reinterpret_cast<__nv_bfloat162*>(ob + r0 * on + d) =
              __floats2bfloat162_rn(of[mt][dt][0] * inv0, of[mt][dt][1] * inv0);
        }
        if (r1 < nq) {
          *reinterpret_cast<__nv_bfloat162*>(ob + r1 * on + d) =
              __floats2bfloat162_rn(of[mt][dt][2] * inv1, of[mt][dt][3] * inv1);
        }
      }
    }
  }
}

// One thread per 4 head-dim values of one (b, row, h): O [B, Nq, H, D] from the splits' partials.
template <int D>
__device__ __forceinline__ void flash_combine(const Partial part, __nv_bfloat16* __restrict__ o, int batch, int heads,
                                              int nq) {
  const long long i = (long long)blockIdx.x * blockDim.x + threadIdx.x;
  const long long rows = (long long)batch * nq * heads;
  if (i >= rows * (D / 4)) return;
  const int d = (int)(i % (D / 4)) * 4;
  const long long r = i / (D / 4);  // (b, row, h) with h fastest: the output's order
  const int h = (int)(r % heads), row = (int)((r / heads) % nq), b = (int)(r / ((long long)heads * nq));
  const long long per_split = (long long)batch * heads * nq;
  const long long lrow = ((long long)b * heads + h) * nq + row;
  float mx = -__int_as_float(0x7f800000);
  for (int s = 0; s < part.splits; ++s) mx = fmaxf(mx, part.lse[s * per_split + lrow]);
  float acc[4] = {0.f, 0.f, 0.f, 0.f}, wsum = 0.f;
  if (mx != -__int_as_float(0x7f800000)) {
    for (int s = 0; s < part.splits; ++s) {
      const float w = fast_exp2(part.lse[s * per_split + lrow] - mx);
      const float4 p = *reinterpret_cast<const float4*>(part.o + (s * per_split + lrow) * D + d);
      acc[0] += w * p.x;
      acc[1] += w * p.y;
      acc[2] += w * p.z;
      acc[3] += w * p.w;
      wsum += w;
    }
  }
  const float inv = wsum > 0.f ? 1.f / wsum : 0.f;
  __nv_bfloat16* out = o + r * D + d;
  *reinterpret_cast<__nv_bfloat162*>(out) = __floats2bfloat162_rn(acc[0] * inv, acc[1] * inv);
  *reinterpret_cast<__nv_bfloat162*>(out + 2) = __floats2bfloat162_rn(acc[2] * inv, acc[3] * inv);
}

}  // namespace

// flash_attn_bf16_d<D>: one segment per operand; flash_attn_joint_bf16_d<D>: up to three;
// flash_attn_split_bf16_d<D>: up to three, keys split over blocks (then flash_combine_d<D>);
// flash_attn_wide_bf16_d128: one segment, 128-row blocks (the launcher uses it unmasked only).
#define FLASH_ENTRY(D)                                                                                          \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                         \
      flash_attn_bf16_d##D(const Segs q, const Segs k, const Segs v, const float* mask, __nv_bfloat16* o,      \
                           int heads, long long mask_ld, int has_mask, float scale_log2) {                      \
    flash_fwd<D, 1, false, 1>(q, k, v, mask, o, heads, mask_ld, has_mask, scale_log2, Partial{});               \
  }                                                                                                             \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                         \
      flash_attn_joint_bf16_d##D(const Segs q, const Segs k, const Segs v, const float* mask, __nv_bfloat16* o, \
                                 int heads, long long mask_ld, int has_mask, float scale_log2) {                \
    flash_fwd<D, 3, false, 1>(q, k, v, mask, o, heads, mask_ld, has_mask, scale_log2, Partial{});               \
  }                                                                                                             \
  extern "C" __global__ void __launch_bounds__(THREADS)                                                         \
      flash_attn_split_bf16_d##D(const Segs q, const Segs k, const Segs v, const float* mask, int heads,       \
                                 long long mask_ld, int has_mask, float scale_log2, const Partial part) {      \
    flash_fwd<D, 3, true, 1>(q, k, v, mask, nullptr, heads, mask_ld, has_mask, scale_log2, part);               \
  }                                                                                                             \
  extern "C" __global__ void flash_combine_d##D(const Partial part, __nv_bfloat16* o, int batch, int heads,    \
                                                int nq) {                                                       \
    flash_combine<D>(part, o, batch, heads, nq);                                                                \
  }

FLASH_ENTRY(32)
FLASH_ENTRY(64)
FLASH_ENTRY(128)

extern "C" __global__ void __launch_bounds__(THREADS)
    flash_attn_wide_bf16_d128(const Segs q, const Segs k, const Segs v, const float* mask, __nv_bfloat16* o, int heads,
                              long long mask_ld, int has_mask, float scale_log2) {
  flash_fwd<128, 1, false, 2>(q, k, v, mask, o, heads, mask_ld, has_mask, scale_log2, Partial{});
}
