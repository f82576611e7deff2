// Fused CPU kernel of the `fast` field: multiresolution hash encoding + density MLP +
// colour MLP, forward and backward, in blocks of samples that stay in cache.
//
// Mirrors mvgnerf/nerf/fields.py (the pure-torch reference it is tested against):
//   enc  = hash_encode(x01)                         [N, L*F]
//   g    = Wd_k(... relu(Wd_0 enc + b) ...)         [N, G]   density MLP, raw outputs
//   sigma= exp(min(g[:,0], 15))                     [N]      clamped_exp (0 gradient on the clamp)
//   ci   = [g, sh]                                  [N, G + 16]
//   rgb  = sigmoid(Wc_k(... relu(Wc_0 ci + b) ...)) [N, 3]
// Hash: instant-ngp's (x * 1) ^ (y * 2654435761) ^ (z * 805459861) mod T for levels
// whose dense grid (res + 1)^3 exceeds T, dense indexing otherwise.
// The encoding runs level by level over a block of samples (one level's table slice
// stays in cache). The table gradient is scattered level by level (one thread owns a
// level), so the backward is deterministic and needs no atomics.
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <cmath>
#include <cstdint>
#include <memory>
#include <vector>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define MVG_AVX2 1
#endif

namespace {

constexpr uint32_t kP1 = 2654435761u;
constexpr uint32_t kP2 = 805459861u;
constexpr int kBlock = 128;
constexpr float kMaxLogSigma = 15.0f;
const float kMaxSigma = std::exp(kMaxLogSigma);  // sigma on the clamp
constexpr int kPrefetch = 4;  // groups of 8 samples whose table rows are prefetched ahead

struct Grid {
  const float* table;  // [L * T, F]
  const int64_t* res;  // [L]
  int64_t L, T, F;
};

// Corner indices and trilinear weights of x in a level.
inline void corners(const float* x, int64_t res, int64_t T, int64_t* idx, float* w) {
  int64_t i0[3];
  float f[3];
  for (int k = 0; k < 3; ++k) {
    const float p = x[k] * static_cast<float>(res);
    float fl = std::floor(p);
    fl = std::min(std::max(fl, 0.0f), static_cast<float>(res - 1));
    i0[k] = static_cast<int64_t>(fl);
    f[k] = p - fl;
  }
  const int64_t side = res + 1;
  const bool dense = side * side * side <= T;
  for (int c = 0; c < 8; ++c) {
    const int64_t cx = i0[0] + (c & 1), cy = i0[1] + ((c >> 1) & 1), cz = i0[2] + ((c >> 2) & 1);
    w[c] = ((c & 1) ? f[0] : 1.0f - f[0]) * (((c >> 1) & 1) ? f[1] : 1.0f - f[1]) *
           (((c >> 2) & 1) ? f[2] : 1.0f - f[2]);
    if (dense) {
      idx[c] = cx + side * (cy + side * cz);
    } else {
      const uint32_t h = static_cast<uint32_t>(cx) ^ (static_cast<uint32_t>(cy) * kP1) ^
                         (static_cast<uint32_t>(cz) * kP2);
      idx[c] = static_cast<int64_t>(h) & (T - 1);
    }
  }
}

inline void encode_level_scalar(const Grid& g, int64_t l, const float* x, float* out) {
  int64_t idx[8];
  float w[8];
  corners(x, g.res[l], g.T, idx, w);
  const float* tab = g.table + l * g.T * g.F;
  for (int64_t f = 0; f < g.F; ++f) {
    float acc = 0.0f;
    for (int c = 0; c < 8; ++c) acc += w[c] * tab[idx[c] * g.F + f];
    out[l * g.F + f] = acc;
  }
}

inline bool vector_levels(const Grid& g) {
#ifdef MVG_AVX2
  return g.F == 2 && g.T * 2 < (int64_t{1} << 31);
#else
  (void)g;
  return false;
#endif
}

Grid make_grid(const at::Tensor& table, const at::Tensor& res, int64_t T) {
  return Grid{table.data_ptr<float>(), res.data_ptr<int64_t>(), res.numel(), T, table.size(1)};
}

#ifdef MVG_AVX2
// Eight samples (one per AVX2 lane) in one level: corner rows within the level's table
// idx[c][s] and trilinear weights w[c][s]. Same arithmetic as corners().
// Lookups are then scalar loads: AVX2 gathers are slower than loads on some CPUs.
struct Corners8 {
  alignas(32) int32_t idx[8][8];
  alignas(32) float w[8][8];
};

inline void corners8(const float* const xyz[3], int64_t res, int64_t T, Corners8& out) {
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
  const __m256 rf = _mm256_set1_ps(static_cast<float>(res)), rm = _mm256_set1_ps(static_cast<float>(res - 1));
  __m256i i[3];
  __m256 f[2][3];
  for (int k = 0; k < 3; ++k) {
    const __m256 p = _mm256_mul_ps(_mm256_loadu_ps(xyz[k]), rf);
    const __m256 fl = _mm256_min_ps(_mm256_max_ps(_mm256_floor_ps(p), zero), rm);
    i[k] = _mm256_cvttps_epi32(fl);
    f[1][k] = _mm256_sub_ps(p, fl);
    f[0][k] = _mm256_sub_ps(one, f[1][k]);
  }
  const int64_t side = res + 1;
  if (side * side * side <= T) {
    const int32_t s1 = static_cast<int32_t>(side), s2 = static_cast<int32_t>(side * side);
    const __m256i base = _mm256_add_epi32(_mm256_add_epi32(i[0], _mm256_mullo_epi32(i[1], _mm256_set1_epi32(s1))),
                                          _mm256_mullo_epi32(i[2], _mm256_set1_epi32(s2)));
    for (int c = 0; c < 8; ++c) {
      const int32_t o = (c & 1) + ((c >> 1) & 1) * s1 + (c >> 2) * s2;
      _mm256_store_si256(reinterpret_cast<__m256i*>(out.idx[c]), _mm256_add_epi32(base, _mm256_set1_epi32(o)));
    }
  } else {
    const __m256i p1 = _mm256_set1_epi32(static_cast<int32_t>(kP1)), p2 = _mm256_set1_epi32(static_cast<int32_t>(kP2));
    const __m256i mask = _mm256_set1_epi32(static_cast<int32_t>(T - 1));
    const __m256i hy0 = _mm256_mullo_epi32(i[1], p1), hz0 = _mm256_mullo_epi32(i[2], p2);
    const __m256i hy1 = _mm256_add_epi32(hy0, p1), hz1 = _mm256_add_epi32(hz0, p2);
    const __m256i x[2] = {i[0], _mm256_add_epi32(i[0], _mm256_set1_epi32(1))};
    const __m256i yz[4] = {_mm256_xor_si256(hy0, hz0), _mm256_xor_si256(hy1, hz0), _mm256_xor_si256(hy0, hz1),
                           _mm256_xor_si256(hy1, hz1)};
    for (int c = 0; c < 8; ++c)
      _mm256_store_si256(reinterpret_cast<__m256i*>(out.idx[c]),
                         _mm256_and_si256(_mm256_xor_si256(x[c & 1], yz[c >> 1]), mask));
  }
  for (int c = 0; c < 8; ++c)
    _mm256_store_ps(out.w[c], _mm256_mul_ps(_mm256_mul_ps(f[c & 1][0], f[(c >> 1) & 1][1]), f[c >> 2][2]));
}
#endif

// Encodes B <= kBlock samples into out [B, ld] (columns 0..L*F), level by level so that
// one level's table stays in cache for the whole block. The lookups are latency bound:
// all corners of a level are computed first and their rows prefetched a few groups ahead.
inline void encode_block(const Grid& g, const float* x, int B, float* out, int64_t ld) {
#ifdef MVG_AVX2
  if (vector_levels(g)) {
    alignas(32) float xs[3][kBlock + 8];
    const int B8 = (B + 7) & ~7;
    for (int b = 0; b < B8; ++b)
      for (int k = 0; k < 3; ++k) xs[k][b] = b < B ? x[b * 3 + k] : 0.0f;
    Corners8 cs[kBlock / 8];
    const int ng = (B + 7) / 8;
    for (int64_t l = 0; l < g.L; ++l) {
      const float* tab = g.table + l * g.T * 2;
      for (int gi = 0; gi < ng; ++gi) {
        const float* xyz[3] = {xs[0] + gi * 8, xs[1] + gi * 8, xs[2] + gi * 8};
        corners8(xyz, g.res[l], g.T, cs[gi]);
      }
      for (int gi = 0; gi < std::min(ng, kPrefetch); ++gi)
        for (int c = 0; c < 8; c += 2)
          for (int s = 0; s < 8; ++s) _mm_prefetch(reinterpret_cast<const char*>(tab + 2 * cs[gi].idx[c][s]), _MM_HINT_T0);
      for (int gi = 0; gi < ng; ++gi) {
        if (gi + kPrefetch < ng)
          for (int c = 0; c < 8; c += 2)
            for (int s = 0; s < 8; ++s) _mm_prefetch(reinterpret_cast<const char*>(tab + 2 * cs[gi + kPrefetch].idx[c][s]), _MM_HINT_T0);
        const int b0 = gi * 8;
        const int n = std::min(8, B - b0);
        for (int s = 0; s < n; ++s) {
          float a0 = 0.0f, a1 = 0.0f;
          for (int c = 0; c < 8; ++c) {
            const float* t = tab + 2 * cs[gi].idx[c][s];
            a0 += cs[gi].w[c][s] * t[0];
            a1 += cs[gi].w[c][s] * t[1];
          }
          float* o = out + (b0 + s) * ld + l * 2;
          o[0] = a0;
          o[1] = a1;
        }
      }
    }
    return;
  }
#endif
  for (int b = 0; b < B; ++b)
    for (int64_t l = 0; l < g.L; ++l) encode_level_scalar(g, l, x + b * 3, out + b * ld);
}

// Small GEMMs on a block of samples, the MLPs' inner loops. With AVX2+FMA a register-
// blocked micro-kernel (4 rows x 16 columns of accumulators); otherwise plain loops
// that the compiler vectorises.
// Y[B, N] = X[B, K] @ Bm[K, N] (+ bias[N]) (+ relu); Bm row-major with row stride ldb,
// Y with row stride ldy.
inline void gemm_rows(const float* __restrict X, int B, int K, const float* __restrict Bm, int ldb, int N,
                      const float* __restrict bias, float* __restrict Y, int ldy, bool relu) {
  int r = 0;
#ifdef MVG_AVX2
  if (N % 8 == 0) {
    for (; r + 4 <= B; r += 4) {
      const float* x0 = X + (r + 0) * K;
      const float* x1 = X + (r + 1) * K;
      const float* x2 = X + (r + 2) * K;
      const float* x3 = X + (r + 3) * K;
      int c = 0;
      for (; c + 16 <= N; c += 16) {
        __m256 a00, a01, a10, a11, a20, a21, a30, a31;
        if (bias != nullptr) {
          a00 = a10 = a20 = a30 = _mm256_loadu_ps(bias + c);
          a01 = a11 = a21 = a31 = _mm256_loadu_ps(bias + c + 8);
        } else {
          a00 = a10 = a20 = a30 = a01 = a11 = a21 = a31 = _mm256_setzero_ps();
        }
        for (int k = 0; k < K; ++k) {
          const __m256 b0 = _mm256_loadu_ps(Bm + k * ldb + c);
          const __m256 b1 = _mm256_loadu_ps(Bm + k * ldb + c + 8);
          __m256 v = _mm256_broadcast_ss(x0 + k);
          a00 = _mm256_fmadd_ps(v, b0, a00); a01 = _mm256_fmadd_ps(v, b1, a01);
          v = _mm256_broadcast_ss(x1 + k);
          a10 = _mm256_fmadd_ps(v, b0, a10); a11 = _mm256_fmadd_ps(v, b1, a11);
          v = _mm256_broadcast_ss(x2 + k);
          a20 = _mm256_fmadd_ps(v, b0, a20); a21 = _mm256_fmadd_ps(v, b1, a21);
          v = _mm256_broadcast_ss(x3 + k);
          a30 = _mm256_fmadd_ps(v, b0, a30); a31 = _mm256_fmadd_ps(v, b1, a31);
        }
        if (relu) {
          const __m256 z = _mm256_setzero_ps();
          a00 = _mm256_max_ps(a00, z); a01 = _mm256_max_ps(a01, z); a10 = _mm256_max_ps(a10, z);
          a11 = _mm256_max_ps(a11, z); a20 = _mm256_max_ps(a20, z); a21 = _mm256_max_ps(a21, z);
          a30 = _mm256_max_ps(a30, z); a31 = _mm256_max_ps(a31, z);
        }
        _mm256_storeu_ps(Y + (r + 0) * ldy + c, a00); _mm256_storeu_ps(Y + (r + 0) * ldy + c + 8, a01);
        _mm256_storeu_ps(Y + (r + 1) * ldy + c, a10); _mm256_storeu_ps(Y + (r + 1) * ldy + c + 8, a11);
        _mm256_storeu_ps(Y + (r + 2) * ldy + c, a20); _mm256_storeu_ps(Y + (r + 2) * ldy + c + 8, a21);
        _mm256_storeu_ps(Y + (r + 3) * ldy + c, a30); _mm256_storeu_ps(Y + (r + 3) * ldy + c + 8, a31);
      }
      for (; c < N; c += 8) {
        __m256 a0, a1, a2, a3;
        a0 = a1 = a2 = a3 = bias != nullptr ? _mm256_loadu_ps(bias + c) : _mm256_setzero_ps();
        for (int k = 0; k < K; ++k) {
          const __m256 b0 = _mm256_loadu_ps(Bm + k * ldb + c);
          a0 = _mm256_fmadd_ps(_mm256_broadcast_ss(x0 + k), b0, a0);
          a1 = _mm256_fmadd_ps(_mm256_broadcast_ss(x1 + k), b0, a1);
          a2 = _mm256_fmadd_ps(_mm256_broadcast_ss(x2 + k), b0, a2);
          a3 = _mm256_fmadd_ps(_mm256_broadcast_ss(x3 + k), b0, a3);
        }
        if (relu) {
          const __m256 z = _mm256_setzero_ps();
          a0 = _mm256_max_ps(a0, z); a1 = _mm256_max_ps(a1, z); a2 = _mm256_max_ps(a2, z); a3 = _mm256_max_ps(a3, z);
        }
        _mm256_storeu_ps(Y + (r + 0) * ldy + c, a0); _mm256_storeu_ps(Y + (r + 1) * ldy + c, a1);
        _mm256_storeu_ps(Y + (r + 2) * ldy + c, a2); _mm256_storeu_ps(Y + (r + 3) * ldy + c, a3);
      }
    }
  }
#endif
  for (; r < B; ++r) {
    const float* x = X + r * K;
    float* y = Y + r * ldy;
    for (int c = 0; c < N; ++c) y[c] = bias != nullptr ? bias[c] : 0.0f;
    for (int k = 0; k < K; ++k) {
      const float xk = x[k];
      const float* b = Bm + k * ldb;
      for (int c = 0; c < N; ++c) y[c] += xk * b[c];
    }
    if (relu)
      for (int c = 0; c < N; ++c) y[c] = y[c] > 0.0f ? y[c] : 0.0f;
  }
}

// dW[N, K] += dY[B, N]^T @ X[B, K]  and  db[N] += sum_b dY[b, :]
inline void gemm_tn_acc(const float* __restrict dY, const float* __restrict X, int B, int N, int K,
                        float* __restrict dW, float* __restrict db) {
  for (int b = 0; b < B; ++b)
    for (int n = 0; n < N; ++n) db[n] += dY[b * N + n];
  int n = 0;
#ifdef MVG_AVX2
  if (K % 8 == 0) {
    for (; n + 4 <= N; n += 4) {
      int k = 0;
      for (; k + 16 <= K; k += 16) {
        __m256 a00 = _mm256_loadu_ps(dW + (n + 0) * K + k), a01 = _mm256_loadu_ps(dW + (n + 0) * K + k + 8);
        __m256 a10 = _mm256_loadu_ps(dW + (n + 1) * K + k), a11 = _mm256_loadu_ps(dW + (n + 1) * K + k + 8);
        __m256 a20 = _mm256_loadu_ps(dW + (n + 2) * K + k), a21 = _mm256_loadu_ps(dW + (n + 2) * K + k + 8);
        __m256 a30 = _mm256_loadu_ps(dW + (n + 3) * K + k), a31 = _mm256_loadu_ps(dW + (n + 3) * K + k + 8);
        for (int b = 0; b < B; ++b) {
          const __m256 x0 = _mm256_loadu_ps(X + b * K + k), x1 = _mm256_loadu_ps(X + b * K + k + 8);
          const float* dy = dY + b * N + n;
          __m256 v = _mm256_broadcast_ss(dy + 0);
          a00 = _mm256_fmadd_ps(v, x0, a00); a01 = _mm256_fmadd_ps(v, x1, a01);
          v = _mm256_broadcast_ss(dy + 1);
          a10 = _mm256_fmadd_ps(v, x0, a10); a11 = _mm256_fmadd_ps(v, x1, a11);
          v = _mm256_broadcast_ss(dy + 2);
          a20 = _mm256_fmadd_ps(v, x0, a20); a21 = _mm256_fmadd_ps(v, x1, a21);
          v = _mm256_broadcast_ss(dy + 3);
          a30 = _mm256_fmadd_ps(v, x0, a30); a31 = _mm256_fmadd_ps(v, x1, a31);
        }
        _mm256_storeu_ps(dW + (n + 0) * K + k, a00); _mm256_storeu_ps(dW + (n + 0) * K + k + 8, a01);
        _mm256_storeu_ps(dW + (n + 1) * K + k, a10); _mm256_storeu_ps(dW + (n + 1) * K + k + 8, a11);
        _mm256_storeu_ps(dW + (n + 2) * K + k, a20); _mm256_storeu_ps(dW + (n + 2) * K + k + 8, a21);
        _mm256_storeu_ps(dW + (n + 3) * K + k, a30); _mm256_storeu_ps(dW + (n + 3) * K + k + 8, a31);
      }
      for (; k < K; k += 8) {
        __m256 a0 = _mm256_loadu_ps(dW + (n + 0) * K + k), a1 = _mm256_loadu_ps(dW + (n + 1) * K + k);
        __m256 a2 = _mm256_loadu_ps(dW + (n + 2) * K + k), a3 = _mm256_loadu_ps(dW + (n + 3) * K + k);
        for (int b = 0; b < B; ++b) {
          const __m256 x0 = _mm256_loadu_ps(X + b * K + k);
          const float* dy = dY + b * N + n;
          a0 = _mm256_fmadd_ps(_mm256_broadcast_ss(dy + 0), x0, a0);
          a1 = _mm256_fmadd_ps(_mm256_broadcast_ss(dy + 1), x0, a1);
          a2 = _mm256_fmadd_ps(_mm256_broadcast_ss(dy + 2), x0, a2);
          a3 = _mm256_fmadd_ps(_mm256_broadcast_ss(dy + 3), x0, a3);
        }
        _mm256_storeu_ps(dW + (n + 0) * K + k, a0); _mm256_storeu_ps(dW + (n + 1) * K + k, a1);
        _mm256_storeu_ps(dW + (n + 2) * K + k, a2); _mm256_storeu_ps(dW + (n + 3) * K + k, a3);
      }
    }
    // remaining rows (e.g. a 3-channel output layer): one row of dW, 32 columns in registers
    for (; n < N; ++n) {
      float* dw = dW + n * K;
      int k = 0;
      for (; k + 32 <= K; k += 32) {
        __m256 a0 = _mm256_loadu_ps(dw + k), a1 = _mm256_loadu_ps(dw + k + 8);
        __m256 a2 = _mm256_loadu_ps(dw + k + 16), a3 = _mm256_loadu_ps(dw + k + 24);
        for (int b = 0; b < B; ++b) {
          const __m256 v = _mm256_broadcast_ss(dY + b * N + n);
          const float* x = X + b * K + k;
          a0 = _mm256_fmadd_ps(v, _mm256_loadu_ps(x), a0);
          a1 = _mm256_fmadd_ps(v, _mm256_loadu_ps(x + 8), a1);
          a2 = _mm256_fmadd_ps(v, _mm256_loadu_ps(x + 16), a2);
          a3 = _mm256_fmadd_ps(v, _mm256_loadu_ps(x + 24), a3);
        }
        _mm256_storeu_ps(dw + k, a0); _mm256_storeu_ps(dw + k + 8, a1);
        _mm256_storeu_ps(dw + k + 16, a2); _mm256_storeu_ps(dw + k + 24, a3);
      }
      for (; k < K; k += 8) {
        __m256 a0 = _mm256_loadu_ps(dw + k);
        for (int b = 0; b < B; ++b) a0 = _mm256_fmadd_ps(_mm256_broadcast_ss(dY + b * N + n), _mm256_loadu_ps(X + b * K + k), a0);
        _mm256_storeu_ps(dw + k, a0);
      }
    }
  }
#endif
  for (; n < N; ++n) {
    float* dw = dW + n * K;
    for (int b = 0; b < B; ++b) {
      const float g = dY[b * N + n];
      const float* x = X + b * K;
      for (int k = 0; k < K; ++k) dw[k] += g * x[k];
    }
  }
}

// Backward of one layer, dY already multiplied by the activation's derivative:
// dW += dY^T X, db += sum dY, dX[:, :dx_cols] = dY W[:, :dx_cols] (if dX is not null).
inline void linear_bwd(const float* X, const float* dY, int B, int in, int out, const float* W, float* dW,
                       float* db, float* dX, int dx_cols) {
  gemm_tn_acc(dY, X, B, out, in, dW, db);
  if (dX != nullptr) gemm_rows(dY, B, out, W, in, dx_cols, nullptr, dX, dx_cols, false);
}

struct MLP {
  std::vector<const float*> W, b;  // W: [out, in] (torch layout)
  std::vector<at::Tensor> WT_t;    // transposed copies [in, outp] and biases [outp], kept alive
  std::vector<const float*> WT, bp;
  std::vector<int> in, out, outp;  // outp: out rounded up to 8 (zero columns) for the vector GEMM
  int64_t n_params = 0;  // sum of out*in + out

  MLP(const std::vector<at::Tensor>& weights, const std::vector<at::Tensor>& biases) {
    TORCH_CHECK(weights.size() == biases.size() && !weights.empty(), "MLP needs matching weights and biases");
    for (size_t l = 0; l < weights.size(); ++l) {
      const auto& w = weights[l];
      TORCH_CHECK(w.dim() == 2 && w.is_contiguous() && w.scalar_type() == at::kFloat, "weights must be contiguous float32 [out, in]");
      TORCH_CHECK(biases[l].is_contiguous() && biases[l].numel() == w.size(0), "bias size mismatch");
      if (l > 0) TORCH_CHECK(w.size(1) == out.back(), "layer sizes do not chain");
      const int64_t o = w.size(0), op = (o + 7) / 8 * 8;
      W.push_back(w.data_ptr<float>());
      b.push_back(biases[l].data_ptr<float>());
      at::Tensor wt = at::zeros({w.size(1), op}, w.options()), bt = at::zeros({op}, w.options());
      wt.narrow(1, 0, o).copy_(w.t());
      bt.narrow(0, 0, o).copy_(biases[l]);
      WT_t.push_back(wt);
      WT_t.push_back(bt);
      WT.push_back(wt.data_ptr<float>());
      bp.push_back(bt.data_ptr<float>());
      in.push_back(static_cast<int>(w.size(1)));
      out.push_back(static_cast<int>(o));
      outp.push_back(static_cast<int>(op));
      n_params += w.numel() + w.size(0);
    }
  }
  size_t layers() const { return W.size(); }
};

// Forward through an MLP on a block. inputs[l] is where layer l's input lives
// (inputs[0] holds the block input; later ones receive hidden activations). The last
// layer writes its first last_cols columns (a multiple of 8, <= outp) with row stride ldo.
inline void mlp_fwd(const MLP& m, int B, std::vector<float*>& inputs, float* out, int ldo, int last_cols) {
  for (size_t l = 0; l < m.layers(); ++l) {
    const bool last = l + 1 == m.layers();
    if (last) {
      gemm_rows(inputs[l], B, m.in[l], m.WT[l], m.outp[l], last_cols, m.bp[l], out, ldo, false);
    } else {
      TORCH_CHECK(m.outp[l] == m.out[l], "hidden widths must be multiples of 8");
      gemm_rows(inputs[l], B, m.in[l], m.WT[l], m.outp[l], m.out[l], m.bp[l], inputs[l + 1], m.out[l], true);
    }
  }
}

// Backward through an MLP on a block: dout [B, out_last] (w.r.t. the raw output; with
// last_out >= 0 only the first last_out outputs have a gradient and dout is [B, last_out]),
// grads accumulated into g (laid out layer by layer: W then b); d_in [B, d_in_cols]
// receives the gradient w.r.t. the first d_in_cols MLP inputs (if not null).
// scratch holds 2 * B * max_width floats.
inline void mlp_bwd(const MLP& m, int B, const std::vector<const float*>& inputs, const float* dout, float* g,
                    float* d_in, int d_in_cols, float* scratch, int max_width, int last_out = -1) {
  int64_t offset[16];
  TORCH_CHECK(m.layers() <= 16, "at most 16 layers");
  int64_t off = 0;
  for (size_t l = 0; l < m.layers(); ++l) {
    offset[l] = off;
    off += static_cast<int64_t>(m.out[l]) * m.in[l] + m.out[l];
  }
  const float* dy = dout;
  float* bufs[2] = {scratch, scratch + static_cast<int64_t>(B) * max_width};
  for (int l = static_cast<int>(m.layers()) - 1; l >= 0; --l) {
    float* dW = g + offset[l];
    float* db = dW + static_cast<int64_t>(m.out[l]) * m.in[l];
    float* dx = l == 0 ? d_in : bufs[l & 1];
    const int out = l + 1 == static_cast<int>(m.layers()) && last_out >= 0 ? last_out : m.out[l];
    linear_bwd(inputs[l], dy, B, m.in[l], out, m.W[l], dW, db, dx, l == 0 ? d_in_cols : m.in[l]);
    if (l > 0) {
      // through the ReLU that produced inputs[l]
      const float* act = inputs[l];
      const int64_t n = static_cast<int64_t>(B) * m.in[l];
      for (int64_t k = 0; k < n; ++k) dx[k] = act[k] <= 0.0f ? 0.0f : dx[k];  // select: vectorises
    }
    dy = dx;
  }
}

std::vector<at::Tensor> check_list(const c10::List<at::Tensor>& list) {
  std::vector<at::Tensor> v;
  for (const at::Tensor& t : list) v.push_back(t);
  return v;
}

void check_table(const at::Tensor& table, const at::Tensor& res, int64_t T) {
  TORCH_CHECK(table.device().is_cpu(), "the fused field kernel runs on the CPU");
  TORCH_CHECK(table.dim() == 2 && table.is_contiguous() && table.scalar_type() == at::kFloat, "table must be contiguous float32 [L*T, F]");
  TORCH_CHECK(res.scalar_type() == at::kLong && res.is_contiguous(), "res must be int64");
  TORCH_CHECK((T & (T - 1)) == 0, "hash table size must be a power of two");
  TORCH_CHECK(table.size(0) == res.numel() * T, "table rows must be L * T");
}

void check_grid(const at::Tensor& x01, const at::Tensor& table, const at::Tensor& res, int64_t T) {
  TORCH_CHECK(x01.device().is_cpu(), "the fused field kernel runs on the CPU");
  TORCH_CHECK(x01.dim() == 2 && x01.size(1) == 3 && x01.is_contiguous() && x01.scalar_type() == at::kFloat, "x01 must be contiguous float32 [N, 3]");
  check_table(table, res, T);
}

// rows [N] int64, each in [0, E): the row of each sample in a store of E rows.
const int64_t* check_rows(const at::Tensor& rows, int64_t E) {
  TORCH_CHECK(rows.scalar_type() == at::kLong && rows.is_contiguous() && rows.dim() == 1, "rows must be int64 [N]");
  const int64_t* rp = rows.data_ptr<int64_t>();
  for (int64_t n = 0; n < rows.numel(); ++n) TORCH_CHECK(rp[n] >= 0 && rp[n] < E, "row index out of range");
  return rp;
}

// out[b, :] = src[rows[b], :] for b < B (width cols).
inline void gather_rows(const float* src, int64_t cols, const int64_t* rows, int B, float* out) {
  for (int b = 0; b < B; ++b) std::copy(src + rows[b] * cols, src + (rows[b] + 1) * cols, out + b * cols);
}

int max_width(const MLP& a, const MLP* b) {
  int w = 0;
  for (int v : a.in) w = std::max(w, v);
  for (int v : a.outp) w = std::max(w, v);
  if (b != nullptr) {
    for (int v : b->in) w = std::max(w, v);
    for (int v : b->outp) w = std::max(w, v);
  }
  return w;
}

// field_forward's work on N points x01 (xp [N, 3]) into sigma sp [N] and (with col)
// rgb rp [N, 3]; with save_ptrs (one base pointer per density, then colour, layer) the
// inputs of every layer are kept there, row-major [N, in_l], else only in scratch.
void field_forward_into(const Grid& grid, const MLP& dens, const MLP* col, const float* xp, int64_t N,
                        const float* shp, int64_t SH, float* sp, float* rp, const std::vector<float*>& save_ptrs) {
  const int W = max_width(dens, col);
  const bool color = col != nullptr, save = !save_ptrs.empty();
  const int G = dens.out.back();
  const int64_t LF = grid.L * grid.F;
  const int64_t n_blocks = (N + kBlock - 1) / kBlock;

  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    const size_t nd = dens.layers(), nc = color ? col->layers() : 0;
    std::vector<float> scratch(static_cast<size_t>(kBlock) * W * (nd + nc + 2));
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t n0 = blk * kBlock;
      const int B = static_cast<int>(std::min<int64_t>(kBlock, N - n0));
      std::vector<float*> din(nd), cin(nc);
      float* s = scratch.data();
      for (size_t l = 0; l < nd; ++l) {
        din[l] = save ? save_ptrs[l] + n0 * dens.in[l] : s;
        s += static_cast<int64_t>(kBlock) * W;
      }
      for (size_t l = 0; l < nc; ++l) {
        cin[l] = save ? save_ptrs[nd + l] + n0 * col->in[l] : s;
        s += static_cast<int64_t>(kBlock) * W;
      }
      float* gbuf = s;
      s += static_cast<int64_t>(kBlock) * W;
      float* rawc = s;
      encode_block(grid, xp + n0 * 3, B, din[0], LF);
      // without colour only g[:, 0] is needed: the first 8 output columns
      const int gcols = color ? dens.outp.back() : 8;
      mlp_fwd(dens, B, din, gbuf, gcols, gcols);
      for (int b = 0; b < B; ++b) sp[n0 + b] = std::exp(std::min(gbuf[b * gcols], kMaxLogSigma));
      if (color) {
        const int CI = col->in[0], R = col->outp.back();
        for (int b = 0; b < B; ++b) {
          float* ci = cin[0] + static_cast<int64_t>(b) * CI;
          for (int k = 0; k < G; ++k) ci[k] = gbuf[b * gcols + k];
          for (int k = 0; k < SH; ++k) ci[G + k] = shp[(n0 + b) * SH + k];
        }
        mlp_fwd(*col, B, cin, rawc, R, R);
        for (int b = 0; b < B; ++b)
          for (int k = 0; k < 3; ++k) rp[(n0 + b) * 3 + k] = 1.0f / (1.0f + std::exp(-rawc[b * R + k]));
      }
    }
  });
}

// Returns [sigma [N], rgb [N, 3] (or empty), saved activations...]. With save=false
// nothing is saved (inference). Saved: the input of every density layer, then the input
// of every colour layer (the first is [g, sh]).
std::vector<at::Tensor> field_forward(const at::Tensor& x01, const at::Tensor& sh, const at::Tensor& table,
                                      const at::Tensor& res, int64_t T, const c10::List<at::Tensor>& dens_w,
                                      const c10::List<at::Tensor>& dens_b, const c10::List<at::Tensor>& col_w,
                                      const c10::List<at::Tensor>& col_b, bool color, bool save) {
  check_grid(x01, table, res, T);
  const int64_t N = x01.size(0);
  const Grid grid = make_grid(table, res, T);
  const int64_t LF = grid.L * grid.F;
  MLP dens(check_list(dens_w), check_list(dens_b));
  TORCH_CHECK(dens.in[0] == LF, "density MLP input must be L*F");
  const int G = dens.out.back();
  std::unique_ptr<MLP> col;
  if (color) {
    col = std::make_unique<MLP>(check_list(col_w), check_list(col_b));
    TORCH_CHECK(sh.dim() == 2 && sh.size(0) == N && sh.is_contiguous() && sh.scalar_type() == at::kFloat, "sh must be float32 [N, D]");
    TORCH_CHECK(col->in[0] == G + sh.size(1), "colour MLP input must be G + sh dims");
    TORCH_CHECK(col->out.back() == 3, "colour MLP must output 3 channels");
  }
  const int64_t SH = color ? sh.size(1) : 0;
  const auto opts = x01.options();
  at::Tensor sigma = at::empty({N}, opts);
  at::Tensor rgb = color ? at::empty({N, 3}, opts) : at::empty({0}, opts);
  std::vector<at::Tensor> saved;
  if (save) {
    for (size_t l = 0; l < dens.layers(); ++l) saved.push_back(at::empty({N, dens.in[l]}, opts));
    if (color)
      for (size_t l = 0; l < col->layers(); ++l) saved.push_back(at::empty({N, col->in[l]}, opts));
  }
  std::vector<float*> ptrs;
  for (auto& t : saved) ptrs.push_back(t.data_ptr<float>());
  field_forward_into(grid, dens, col.get(), x01.data_ptr<float>(), N, color ? sh.data_ptr<float>() : nullptr, SH,
                     sigma.data_ptr<float>(), color ? rgb.data_ptr<float>() : nullptr, ptrs);
  std::vector<at::Tensor> result{sigma, rgb};
  for (auto& t : saved) result.push_back(t);
  return result;
}

// The field after the density MLP's last hidden layer, for samples whose earlier
// activations are known (the early stop computed them): h [E, H] holds inputs of the
// last density layer, sample n's in row rows[n] (rows [N]; empty: row n, E = N).
// Returns [sigma [N], rgb [N, 3], colour-layer inputs...]: with the density activations
// they make the saved list of field_backward. The direction encoding is per ray:
// sh [R, D], sample n on ray ray[n].
std::vector<at::Tensor> head_forward(const at::Tensor& h, const at::Tensor& sh, const at::Tensor& ray,
                                     const at::Tensor& rows, const at::Tensor& w_last, const at::Tensor& b_last,
                                     const c10::List<at::Tensor>& col_w, const c10::List<at::Tensor>& col_b) {
  TORCH_CHECK(h.dim() == 2 && h.is_contiguous() && h.scalar_type() == at::kFloat, "h must be contiguous float32 [E, H]");
  const bool mapped = rows.numel() > 0 || h.size(0) != ray.numel();
  const int64_t N = mapped ? rows.numel() : h.size(0);
  const int64_t* rowp = mapped ? check_rows(rows, h.size(0)) : nullptr;
  TORCH_CHECK(ray.scalar_type() == at::kLong && ray.is_contiguous() && ray.numel() == N, "ray must be int64 [N]");
  const int64_t* rp_idx = ray.data_ptr<int64_t>();
  MLP last({w_last}, {b_last});
  MLP col(check_list(col_w), check_list(col_b));
  TORCH_CHECK(last.in[0] == h.size(1), "h does not match the last density layer");
  const int G = last.out[0], gcols = last.outp[0];
  TORCH_CHECK(sh.dim() == 2 && sh.is_contiguous() && sh.scalar_type() == at::kFloat, "sh must be float32 [R, D]");
  TORCH_CHECK(col.in[0] == G + sh.size(1) && col.out.back() == 3, "colour MLP must map G + sh dims to 3");
  for (int64_t n = 0; n < N; ++n) TORCH_CHECK(rp_idx[n] >= 0 && rp_idx[n] < sh.size(0), "ray index out of range");
  const int64_t SH = sh.size(1);
  const auto opts = h.options();
  at::Tensor sigma = at::empty({N}, opts), rgb = at::empty({N, 3}, opts);
  std::vector<at::Tensor> saved;
  for (size_t l = 0; l < col.layers(); ++l) saved.push_back(at::empty({N, col.in[l]}, opts));
  const int W = max_width(last, &col);
  const int64_t n_blocks = (N + kBlock - 1) / kBlock;
  const float *hp = h.data_ptr<float>(), *shp = sh.data_ptr<float>();
  float *sp = sigma.data_ptr<float>(), *rp = rgb.data_ptr<float>();
  const int64_t H = last.in[0];
  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> scratch(static_cast<size_t>(kBlock) * (W * 2 + H));
    float *gbuf = scratch.data(), *rawc = gbuf + static_cast<int64_t>(kBlock) * W, *hblk = rawc + static_cast<int64_t>(kBlock) * W;
    std::vector<float*> cin(col.layers());
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t n0 = blk * kBlock;
      const int B = static_cast<int>(std::min<int64_t>(kBlock, N - n0));
      for (size_t l = 0; l < col.layers(); ++l) cin[l] = saved[l].data_ptr<float>() + n0 * col.in[l];
      const float* hb = hp + n0 * H;
      if (mapped) {
        gather_rows(hp, H, rowp + n0, B, hblk);
        hb = hblk;
      }
      gemm_rows(hb, B, H, last.WT[0], gcols, gcols, last.bp[0], gbuf, gcols, false);
      for (int b = 0; b < B; ++b) sp[n0 + b] = std::exp(std::min(gbuf[b * gcols], kMaxLogSigma));
      const int CI = col.in[0], R = col.outp.back();
      for (int b = 0; b < B; ++b) {
        float* ci = cin[0] + static_cast<int64_t>(b) * CI;
        for (int k = 0; k < G; ++k) ci[k] = gbuf[b * gcols + k];
        const float* sr = shp + rp_idx[n0 + b] * SH;
        for (int k = 0; k < SH; ++k) ci[G + k] = sr[k];
      }
      mlp_fwd(col, B, cin, rawc, R, R);
      for (int b = 0; b < B; ++b)
        for (int k = 0; k < 3; ++k) rp[(n0 + b) * 3 + k] = 1.0f / (1.0f + std::exp(-rawc[b * R + k]));
    }
  });
  std::vector<at::Tensor> result{sigma, rgb};
  for (auto& t : saved) result.push_back(t);
  return result;
}

// Returns [grad_table [L*T, F], grads of density layers (W, b)..., grads of colour layers (W, b)...].
// With rows [N] (not empty) sample n's density-layer inputs are in row rows[n] of
// saved[l] (a march's store); the colour-layer inputs are always row n.
std::vector<at::Tensor> field_backward(const at::Tensor& x01, const at::Tensor& grad_sigma, const at::Tensor& grad_rgb,
                                       const at::Tensor& sigma, const at::Tensor& rgb,
                                       const c10::List<at::Tensor>& saved_list, const at::Tensor& rows,
                                       const at::Tensor& table,
                                       const at::Tensor& res, int64_t T, const c10::List<at::Tensor>& dens_w,
                                       const c10::List<at::Tensor>& dens_b, const c10::List<at::Tensor>& col_w,
                                       const c10::List<at::Tensor>& col_b, bool color) {
  check_grid(x01, table, res, T);
  const int64_t N = x01.size(0);
  const Grid grid = make_grid(table, res, T);
  const int64_t LF = grid.L * grid.F;
  MLP dens(check_list(dens_w), check_list(dens_b));
  std::unique_ptr<MLP> col;
  if (color) col = std::make_unique<MLP>(check_list(col_w), check_list(col_b));
  const int G = dens.out.back();
  std::vector<at::Tensor> saved = check_list(saved_list);
  const size_t nd = dens.layers(), nc = color ? col->layers() : 0;
  TORCH_CHECK(saved.size() == nd + nc, "saved activations do not match the MLPs");
  const bool mapped = rows.numel() > 0;
  if (mapped) TORCH_CHECK(rows.numel() == N, "rows must be [N]");
  const int64_t* rowp = mapped ? check_rows(rows, saved[0].size(0)) : nullptr;
  int64_t dens_cols = 0;
  for (size_t l = 0; l < nd; ++l) {
    TORCH_CHECK(saved[l].is_contiguous() && saved[l].size(0) == saved[0].size(0) && saved[l].size(1) == dens.in[l] && (mapped || saved[l].size(0) == N), "saved density inputs do not match");
    dens_cols += dens.in[l];
  }
  TORCH_CHECK(grad_sigma.is_contiguous() && grad_sigma.numel() == N, "grad_sigma must be [N]");
  if (color) TORCH_CHECK(grad_rgb.is_contiguous() && grad_rgb.numel() == 3 * N, "grad_rgb must be [N, 3]");
  const int W = max_width(dens, col.get());
  const int64_t n_dens = dens.n_params, n_col = color ? col->n_params : 0;
  const int n_threads = at::get_num_threads();
  std::vector<std::vector<float>> acc(n_threads, std::vector<float>(n_dens + n_col, 0.0f));
  // d_enc level-major [L, N, F]: each level's scatter then reads it contiguously
  at::Tensor d_enc = at::empty({grid.L, N, grid.F}, x01.options());
  const int64_t n_blocks = (N + kBlock - 1) / kBlock;
  const float* gs = grad_sigma.data_ptr<float>();
  const float* gr = color ? grad_rgb.data_ptr<float>() : nullptr;
  const float* sp = sigma.data_ptr<float>();
  const float* rp = color ? rgb.data_ptr<float>() : nullptr;
  float* dep = d_enc.data_ptr<float>();

  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    const int tid = at::get_thread_num();
    float* g = acc[tid].data();
    std::vector<float> scratch(static_cast<size_t>(kBlock) * W * 5 + static_cast<size_t>(kBlock) * LF +
                               (mapped ? static_cast<size_t>(kBlock) * dens_cols : 0));
    float* gathered = scratch.data() + static_cast<int64_t>(kBlock) * (W * 5 + LF);  // mapped density inputs
    float* d_blk = scratch.data() + static_cast<int64_t>(5) * kBlock * W;  // B * LF
    float* mlp_scratch = scratch.data();                            // 2 * B * W
    float* d_g = scratch.data() + static_cast<int64_t>(2) * kBlock * W;  // B * W
    float* d_ci = d_g + static_cast<int64_t>(kBlock) * W;             // B * W
    float* d_raw = d_ci + static_cast<int64_t>(kBlock) * W;           // B * W
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t n0 = blk * kBlock;
      const int B = static_cast<int>(std::min<int64_t>(kBlock, N - n0));
      std::vector<const float*> din(nd), cin(nc);
      for (size_t l = 0, off = 0; l < nd; off += static_cast<size_t>(kBlock) * dens.in[l], ++l) {
        if (mapped) {
          gather_rows(saved[l].data_ptr<float>(), dens.in[l], rowp + n0, B, gathered + off);
          din[l] = gathered + off;
        } else {
          din[l] = saved[l].data_ptr<float>() + n0 * dens.in[l];
        }
      }
      for (size_t l = 0; l < nc; ++l) cin[l] = saved[nd + l].data_ptr<float>() + n0 * col->in[l];
      // without colour only g[:, 0] (sigma) has a gradient: d_g is [B, 1]
      const int GL = color ? G : 1;
      for (int64_t k = 0; k < static_cast<int64_t>(B) * GL; ++k) d_g[k] = 0.0f;
      if (color) {
        for (int b = 0; b < B; ++b)
          for (int k = 0; k < 3; ++k) {
            const float c = rp[(n0 + b) * 3 + k];
            d_raw[b * 3 + k] = gr[(n0 + b) * 3 + k] * c * (1.0f - c);
          }
        // only the gradient w.r.t. g is needed, not w.r.t. the direction encoding
        mlp_bwd(*col, B, cin, d_raw, g + n_dens, d_ci, G, mlp_scratch, W);
        for (int64_t k = 0; k < static_cast<int64_t>(B) * G; ++k) d_g[k] = d_ci[k];
      }
      for (int b = 0; b < B; ++b) {
        // sigma = exp(min(g0, 15)): its gradient is sigma below the clamp and 0 on it
        // (a gradient there cannot change sigma, and one loss then pushed g0 without end)
        if (sp[n0 + b] < kMaxSigma) d_g[b * GL] += gs[n0 + b] * sp[n0 + b];
      }
      mlp_bwd(dens, B, din, d_g, g, d_blk, static_cast<int>(LF), mlp_scratch, W, GL);
      for (int64_t l = 0; l < grid.L; ++l)
        for (int b = 0; b < B; ++b)
          for (int64_t f = 0; f < grid.F; ++f) dep[(l * N + n0 + b) * grid.F + f] = d_blk[b * LF + l * grid.F + f];
    }
  });

  // scatter d_enc into the table, one level per thread (levels interleaved over the
  // threads to balance cheap coarse and expensive fine levels): deterministic, no atomics.
  // Plain read-modify-writes: merging runs of samples in one cell cost more than it saved.
  at::Tensor grad_table = at::zeros(table.sizes(), table.options());
  float* gt = grad_table.data_ptr<float>();
  const float* xp = x01.data_ptr<float>();
  const int64_t F = grid.F;
#ifdef MVG_AVX2
  const bool vec = vector_levels(grid);
#else
  const bool vec = false;
#endif
  std::vector<float> xs_store;
  if (vec) {  // coordinates as [3, N + 8] for the 8-lane corner computation
    xs_store.assign(3 * (N + 8), 0.0f);
    for (int64_t n = 0; n < N; ++n)
      for (int k = 0; k < 3; ++k) xs_store[k * (N + 8) + n] = xp[n * 3 + k];
  }
  const int n_parts = static_cast<int>(std::min<int64_t>(n_threads, grid.L));
  at::parallel_for(0, n_parts, 1, [&](int64_t p0, int64_t p1) {
    for (int64_t part = p0; part < p1; ++part)
      for (int64_t l = part; l < grid.L; l += n_parts) {
        float* tab = gt + l * grid.T * F;
        const float* dl = dep + l * N * F;
#ifdef MVG_AVX2
        if (vec) {
          Corners8 cs;
          for (int64_t n0 = 0; n0 < N; n0 += 8) {
            const int n = static_cast<int>(std::min<int64_t>(8, N - n0));
            const float* xyz[3] = {xs_store.data() + n0, xs_store.data() + (N + 8) + n0,
                                   xs_store.data() + 2 * (N + 8) + n0};
            corners8(xyz, grid.res[l], grid.T, cs);
            for (int s = 0; s < n; ++s) {
              const float d0 = dl[(n0 + s) * 2], d1 = dl[(n0 + s) * 2 + 1];
              for (int c = 0; c < 8; ++c) {
                float* t = tab + 2 * cs.idx[c][s];
                t[0] += cs.w[c][s] * d0;
                t[1] += cs.w[c][s] * d1;
              }
            }
          }
          continue;
        }
#endif
        for (int64_t n = 0; n < N; ++n) {
          int64_t idx[8];
          float w[8];
          corners(xp + n * 3, grid.res[l], grid.T, idx, w);
          const float* d = dl + n * F;
          for (int c = 0; c < 8; ++c)
            for (int64_t f = 0; f < F; ++f) tab[idx[c] * F + f] += w[c] * d[f];
        }
      }
  });

  // reduce per-thread weight gradients in thread order (deterministic)
  std::vector<float> total(n_dens + n_col, 0.0f);
  for (int t = 0; t < n_threads; ++t)
    for (int64_t k = 0; k < n_dens + n_col; ++k) total[k] += acc[t][k];
  std::vector<at::Tensor> result{grad_table};
  int64_t off = 0;
  auto emit = [&](const MLP& m) {
    for (size_t l = 0; l < m.layers(); ++l) {
      const int64_t nw = static_cast<int64_t>(m.out[l]) * m.in[l];
      at::Tensor gw = at::empty({m.out[l], m.in[l]}, x01.options());
      std::copy(total.begin() + off, total.begin() + off + nw, gw.data_ptr<float>());
      off += nw;
      at::Tensor gb = at::empty({m.out[l]}, x01.options());
      std::copy(total.begin() + off, total.begin() + off + m.out[l], gb.data_ptr<float>());
      off += m.out[l];
      result.push_back(gw);
      result.push_back(gb);
    }
  };
  emit(dens);
  if (color) emit(*col);
  return result;
}

at::Tensor hash_encode(const at::Tensor& x01, const at::Tensor& table, const at::Tensor& res, int64_t T) {
  check_grid(x01, table, res, T);
  const int64_t N = x01.size(0);
  const Grid grid = make_grid(table, res, T);
  at::Tensor out = at::empty({N, grid.L * grid.F}, x01.options());
  const float* xp = x01.data_ptr<float>();
  float* op = out.data_ptr<float>();
  at::parallel_for(0, N, 1024, [&](int64_t b, int64_t e) {
    for (int64_t n = b; n < e; n += kBlock)
      encode_block(grid, xp + n * 3, static_cast<int>(std::min<int64_t>(kBlock, e - n)), op + n * grid.L * grid.F, grid.L * grid.F);
  });
  return out;
}

// ------------------------------------------------------------------ sampler ops
// Mirror OccupancyGrid.query and RadianceModel._early_stop_torch (tested against them).

// A float the compiler cannot fuse into a following multiply-add: the empty asm makes
// it a value of its own (an optimize("fp-contract=off") attribute is not inherited by
// lambdas a function is inlined into).
inline float opaque(float v) {
#if defined(__x86_64__)
  asm("" : "+x"(v));
#elif defined(__aarch64__)
  asm("" : "+w"(v));
#else
  volatile float w = v;
  v = w;
#endif
  return v;
}

// x = o + t d rounded twice, as torch computes it (cell boundaries must agree).
inline void ray_point(const float* o, const float* d, float t, float* x) {
  for (int k = 0; k < 3; ++k) x[k] = o[k] + opaque(t * d[k]);
}

// Whether o + t d lies in the box ab and in an occupied cell of the r^3 grid bp
// (ext: the box's extent, rf = r): OccupancyGrid.query's arithmetic.
inline bool cell_occupied(const float* o, const float* d, float t, const float* ab, const float* ext, float rf,
                          int64_t r, const bool* bp) {
  float x[3];
  ray_point(o, d, t, x);
  bool inside = true;
  int64_t ijk[3];
  for (int k = 0; k < 3; ++k) {
    inside &= (x[k] >= ab[k]) & (x[k] <= ab[3 + k]);
    const float u = (x[k] - ab[k]) / ext[k] * rf;
    ijk[k] = std::clamp<int64_t>(static_cast<int64_t>(u), 0, r - 1);
  }
  return inside && bp[(ijk[0] * r + ijk[1]) * r + ijk[2]];
}

#ifdef MVG_AVX2
// Occupancy of the 8 samples t8[0..8) of one ray (bit j: sample j), the arithmetic of
// march's scalar test lane by lane (x = o + t d as two roundings, then divide, scale).
inline uint32_t occupied8(const float* o, const float* d, const float* t8, const float* ab, const float* ext, float rf,
                          int32_t r, const bool* bp) {
  const __m256 tv = _mm256_loadu_ps(t8);
  __m256 in = _mm256_castsi256_ps(_mm256_set1_epi32(-1));
  __m256i idx = _mm256_setzero_si256();
  const __m256i rv = _mm256_set1_epi32(r), rmax = _mm256_set1_epi32(r - 1), zero = _mm256_setzero_si256();
  for (int k = 0; k < 3; ++k) {
    const __m256 x = _mm256_add_ps(_mm256_set1_ps(o[k]), _mm256_mul_ps(tv, _mm256_set1_ps(d[k])));
    in = _mm256_and_ps(in, _mm256_cmp_ps(x, _mm256_set1_ps(ab[k]), _CMP_GE_OQ));
    in = _mm256_and_ps(in, _mm256_cmp_ps(x, _mm256_set1_ps(ab[3 + k]), _CMP_LE_OQ));
    const __m256 u = _mm256_mul_ps(_mm256_div_ps(_mm256_sub_ps(x, _mm256_set1_ps(ab[k])), _mm256_set1_ps(ext[k])),
                                   _mm256_set1_ps(rf));
    const __m256i c = _mm256_max_epi32(_mm256_min_epi32(_mm256_cvttps_epi32(u), rmax), zero);
    idx = _mm256_add_epi32(_mm256_mullo_epi32(idx, rv), c);
  }
  const int inside = _mm256_movemask_ps(in);
  alignas(32) int32_t id[8];
  _mm256_store_si256(reinterpret_cast<__m256i*>(id), idx);
  uint32_t bits = 0;
  for (int j = 0; j < 8; ++j) bits |= static_cast<uint32_t>(((inside >> j) & 1) && bp[id[j]]) << j;
  return bits;
}
#endif

void check_rays(const at::Tensor& origins, const at::Tensor& dirs, const at::Tensor& t, const at::Tensor& aabb) {
  for (const at::Tensor* a : {&origins, &dirs, &t, &aabb})
    TORCH_CHECK(a->device().is_cpu() && a->is_contiguous() && a->scalar_type() == at::kFloat, "sampler ops take contiguous float32 CPU tensors");
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3 && dirs.sizes() == origins.sizes(), "origins, directions must be [R, 3]");
  TORCH_CHECK(t.dim() == 2 && t.size(0) == origins.size(0), "t must be [R, S]");
  TORCH_CHECK(aabb.numel() == 6, "aabb must be [2, 3]");
}

// [R, S] bool: sample inside the box and in an occupied cell of the resolution^3 grid.
at::Tensor occupancy_mask(const at::Tensor& origins, const at::Tensor& dirs, const at::Tensor& t, const at::Tensor& binary,
                          const at::Tensor& aabb) {
  check_rays(origins, dirs, t, aabb);
  TORCH_CHECK(binary.scalar_type() == at::kBool && binary.is_contiguous(), "binary must be a contiguous bool grid");
  const int64_t R = t.size(0), S = t.size(1), n = binary.numel();
  const int64_t r = std::llround(std::cbrt(static_cast<double>(n)));
  TORCH_CHECK(r * r * r == n, "binary must hold resolution^3 cells");
  at::Tensor out = at::empty({R, S}, t.options().dtype(at::kBool));
  const float *op = origins.data_ptr<float>(), *dp = dirs.data_ptr<float>(), *tp = t.data_ptr<float>(), *ab = aabb.data_ptr<float>();
  const bool* bp = binary.data_ptr<bool>();
  bool* mp = out.data_ptr<bool>();
  const float ext[3] = {ab[3] - ab[0], ab[4] - ab[1], ab[5] - ab[2]};
  const float rf = static_cast<float>(r);
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    for (int64_t ray = b; ray < e; ++ray)
      for (int64_t i = 0; i < S; ++i)
        mp[ray * S + i] = cell_occupied(op + ray * 3, dp + ray * 3, tp[ray * S + i], ab, ext, rf, r, bp);
  });
  return out;
}

// The fast sampler's march: occupancy, intervals and early stop in one pass, on the
// candidates t [R, S] of each ray's [near, far]. A candidate is occupied when its cell
// of the resolution^3 grid `binary` is and far > near. Intervals as sample_intervals:
// [start_i, end_i] between the midpoints of neighbouring samples, clamped to [near, far];
// delta_i = (end_i - start_i) |d|.
// The density runs front to back in rounds of `width` occupied samples over
// the rays whose transmittance is still above eps. Kept: evaluated and
// T_i = exp(-sum_{j<i} sigma_j delta_j) > eps. Occupancy is only tested up to each
// ray's last round, so candidates behind opaque surfaces cost nothing.
// Returns the kept samples in flat [R, S] order: [idx [N] int64, delta [N], x01 [N, 3],
// inside [N] bool, rows [N] int64 (with save; else empty), and with save the input of
// every density layer of every evaluated sample [E, in_l]...]: the saved density
// activations of field_forward, kept sample n's in row rows[n], for head_forward.
std::vector<at::Tensor> march(const at::Tensor& origins, const at::Tensor& dirs, const at::Tensor& t,
                              const at::Tensor& near, const at::Tensor& far, const at::Tensor& dnorm,
                              const at::Tensor& binary, const at::Tensor& aabb, double eps,
                              int64_t width, const at::Tensor& table, const at::Tensor& res, int64_t T,
                              const c10::List<at::Tensor>& dens_w, const c10::List<at::Tensor>& dens_b, bool save) {
  check_rays(origins, dirs, t, aabb);
  const int64_t R = t.size(0), S = t.size(1);
  for (const at::Tensor* a : {&near, &far, &dnorm})
    TORCH_CHECK(a->is_contiguous() && a->scalar_type() == at::kFloat && a->numel() == R, "near, far, dnorm must be float32 [R]");
  TORCH_CHECK(binary.scalar_type() == at::kBool && binary.is_contiguous(), "binary must be a contiguous bool grid");
  TORCH_CHECK(width > 0, "round width must be positive");
  const int64_t ncell = binary.numel();
  const int64_t r = std::llround(std::cbrt(static_cast<double>(ncell)));
  TORCH_CHECK(r * r * r == ncell, "binary must hold resolution^3 cells");
  const float *op = origins.data_ptr<float>(), *dp = dirs.data_ptr<float>(), *tp = t.data_ptr<float>();
  const float *np = near.data_ptr<float>(), *fp = far.data_ptr<float>(), *nrm = dnorm.data_ptr<float>();
  const float* ab = aabb.data_ptr<float>();
  const bool* bp = binary.data_ptr<bool>();
  const float ext[3] = {ab[3] - ab[0], ab[4] - ab[1], ab[5] - ab[2]};
  const float rf = static_cast<float>(r);
  auto occupied = [&](int64_t ray, int64_t i) -> bool {
    return fp[ray] > np[ray] && cell_occupied(op + ray * 3, dp + ray * 3, tp[ray * S + i], ab, ext, rf, r, bp);
  };
  auto delta = [&](int64_t ray, int64_t i) -> float {
    const float* tr = tp + ray * S;
    const float lo = np[ray], hi = fp[ray];
    float a = i == 0 ? lo : 0.5f * (tr[i] + tr[i - 1]);
    float b = i == S - 1 ? hi : 0.5f * (tr[i + 1] + tr[i]);
    a = std::min(std::max(a, lo), hi);
    b = std::min(std::max(b, lo), hi);
    return (b - a) * nrm[ray];
  };
  // per candidate; sigma, dl and the locations are only read where evaluated (uninitialised)
  std::unique_ptr<float[]> sigma(new float[R * S]), dl(new float[R * S]);
  std::vector<float> optical(R, 0.0f);
  std::vector<uint8_t> evaluated(static_cast<size_t>(R * S), 0), active(R, 1);
  std::vector<int64_t> next(R, 0), count(R), offset(R + 1);
  // where each evaluated sample's point and activations are: (round, row)
  std::unique_ptr<int32_t[]> loc_round(new int32_t[R * S]), loc_row(new int32_t[R * S]);
  std::vector<at::Tensor> round_x01, round_inside;
  std::vector<int64_t> round_base;  // first row of each round in the activation store
  std::vector<int64_t> buf, where;
  check_table(table, res, T);
  const Grid grid = make_grid(table, res, T);
  const MLP dens(check_list(dens_w), check_list(dens_b));
  TORCH_CHECK(dens.in[0] == grid.L * grid.F, "density MLP input must be L*F");
  // with save, every round's density-layer inputs go to one store per layer, grown as
  // needed: the kept samples then point at their rows instead of being copied out
  const size_t nl = save ? dens.layers() : 0;
  std::vector<at::Tensor> store(nl);
  int64_t used = 0, cap = 0;
  auto reserve = [&](int64_t need) {
    if (need <= cap) return;
    const int64_t grown = std::max({need, 2 * cap, R * std::min(width, S) * 2});
    for (size_t l = 0; l < nl; ++l) {
      at::Tensor bigger = at::empty({grown, dens.in[l]}, t.options());
      if (used > 0) bigger.narrow(0, 0, used).copy_(store[l].narrow(0, 0, used));
      store[l] = bigger;
    }
    cap = grown;
  };
  const float log_eps = eps > 0 ? -std::log(static_cast<float>(eps)) : INFINITY;
  const int64_t w = std::min(width, S);
  for (;;) {
    // this round's occupied samples of each active ray, in order (per ray, in parallel)
    buf.resize(static_cast<size_t>(R * w));
    at::parallel_for(0, R, 16, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray) {
        count[ray] = 0;
        if (!active[ray]) continue;
        int64_t i = next[ray], taken = 0;
#ifdef MVG_AVX2
        if (fp[ray] > np[ray] && r <= 1024)
          while (i + 8 <= S && taken < w) {  // eight candidates at a time
            uint32_t bits = occupied8(op + ray * 3, dp + ray * 3, tp + ray * S + i, ab, ext, rf, static_cast<int32_t>(r), bp);
            int j = 0;
            for (; j < 8 && taken < w; ++j)
              if ((bits >> j) & 1) buf[ray * w + taken++] = ray * S + i + j;
            i += j;
          }
#endif
        for (; i < S && taken < w; ++i)
          if (occupied(ray, i)) buf[ray * w + taken++] = ray * S + i;
        next[ray] = i;
        count[ray] = taken;
        if (i >= S) active[ray] = 0;  // nothing left after this round
      }
    });
    offset[0] = 0;
    for (int64_t ray = 0; ray < R; ++ray) offset[ray + 1] = offset[ray] + count[ray];
    const int64_t M = offset[R];
    if (M == 0) break;
    where.resize(M);
    const int32_t round = static_cast<int32_t>(round_x01.size());
    at::Tensor x01 = at::empty({M, 3}, t.options());
    at::Tensor inside_t = at::empty({M}, t.options().dtype(at::kBool));
    bool* inside = inside_t.data_ptr<bool>();
    float* xp = x01.data_ptr<float>();
    at::parallel_for(0, R, 16, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray)
        for (int64_t j = 0; j < count[ray]; ++j) {
          const int64_t m = offset[ray] + j, k = buf[ray * w + j];
          where[m] = k;
          loc_round[k] = round;
          loc_row[k] = static_cast<int32_t>(m);
          float x[3];
          ray_point(op + ray * 3, dp + ray * 3, tp[k], x);
          bool in = true;
          for (int c = 0; c < 3; ++c) {
            in &= (x[c] >= ab[c]) & (x[c] <= ab[3 + c]);
            xp[m * 3 + c] = std::clamp((x[c] - ab[c]) / ext[c], 0.0f, 1.0f);
          }
          inside[m] = in;
          dl[k] = delta(ray, k - ray * S);
        }
    });
    at::Tensor sigma_r = at::empty({M}, t.options());
    std::vector<float*> ptrs;
    if (save) {
      reserve(used + M);
      for (size_t l = 0; l < nl; ++l) ptrs.push_back(store[l].data_ptr<float>() + used * dens.in[l]);
    }
    field_forward_into(grid, dens, nullptr, xp, M, nullptr, 0, sigma_r.data_ptr<float>(), nullptr, ptrs);
    const float* sp = sigma_r.data_ptr<float>();
    at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray) {
        for (int64_t m = offset[ray]; m < offset[ray + 1]; ++m) {
          const int64_t k = where[m];
          sigma[k] = inside[m] ? sp[m] : 0.0f;
          evaluated[k] = 1;
          optical[ray] += sigma[k] * dl[k];
        }
        if (active[ray] && !(optical[ray] < log_eps)) active[ray] = 0;
      }
    });
    round_x01.push_back(x01);
    round_inside.push_back(inside_t);
    round_base.push_back(used);
    if (save) used += M;
  }
  // kept samples: count per ray, offsets, then a parallel gather of their rows
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    for (int64_t ray = b; ray < e; ++ray) {
      float acc = 0.0f;  // sum_{j<i} sigma_j delta_j; exp(-acc) > eps in log space
      int64_t c = 0;
      for (int64_t i = 0; i < next[ray]; ++i) {  // the evaluated samples all lie before next
        const int64_t k = ray * S + i;
        if (!evaluated[k]) continue;
        const bool kept = acc < log_eps;
        evaluated[k] = kept;
        c += kept;
        acc += sigma[k] * dl[k];
      }
      count[ray] = c;
    }
  });
  offset[0] = 0;
  for (int64_t ray = 0; ray < R; ++ray) offset[ray + 1] = offset[ray] + count[ray];
  const int64_t N = offset[R];
  at::Tensor idx = at::empty({N}, t.options().dtype(at::kLong)), dk = at::empty({N}, t.options());
  at::Tensor x01 = at::empty({N, 3}, t.options()), inside = at::empty({N}, t.options().dtype(at::kBool));
  at::Tensor rows = at::empty({save ? N : 0}, t.options().dtype(at::kLong));
  int64_t* ip = idx.data_ptr<int64_t>();
  int64_t* rw = rows.data_ptr<int64_t>();
  float *dkp = dk.data_ptr<float>(), *xo = x01.data_ptr<float>();
  bool* io = inside.data_ptr<bool>();
  at::parallel_for(0, R, 16, [&](int64_t b, int64_t e) {
    for (int64_t ray = b; ray < e; ++ray) {
      int64_t n = offset[ray];
      for (int64_t i = 0; i < next[ray]; ++i) {
        const int64_t k = ray * S + i;
        if (!evaluated[k]) continue;
        const int32_t rd = loc_round[k];
        const int64_t row = loc_row[k];
        ip[n] = k;
        dkp[n] = dl[k];
        const float* xs = round_x01[rd].data_ptr<float>() + row * 3;
        for (int c = 0; c < 3; ++c) xo[n * 3 + c] = xs[c];
        io[n] = round_inside[rd].data_ptr<bool>()[row];
        if (save) rw[n] = round_base[rd] + row;
        ++n;
      }
    }
  });
  std::vector<at::Tensor> result{idx, dk, x01, inside, rows};
  for (auto& a : store) result.push_back(a.narrow(0, 0, used));
  return result;
}

// ------------------------------------------------------------ central differences
// The six points x +- h e_k of each x [P, 3], point-major (row 6 p + j; j = 0..2: +h e_j,
// 3..5: -h e_j), as FastField._x01 maps them: [x01 [6P, 3] clamped to [0, 1], inside
// [6P] bool (in the box)]. Mirrors rendering.density_gradient_fd's points.
std::vector<at::Tensor> fd_points(const at::Tensor& x, double h, const at::Tensor& aabb) {
  TORCH_CHECK(x.device().is_cpu() && x.is_contiguous() && x.scalar_type() == at::kFloat && x.dim() == 2 && x.size(1) == 3, "x must be contiguous float32 [P, 3]");
  TORCH_CHECK(aabb.is_contiguous() && aabb.scalar_type() == at::kFloat && aabb.numel() == 6, "aabb must be float32 [2, 3]");
  const int64_t P = x.size(0);
  at::Tensor x01 = at::empty({6 * P, 3}, x.options());
  at::Tensor inside = at::empty({6 * P}, x.options().dtype(at::kBool));
  const float* xp = x.data_ptr<float>();
  const float* ab = aabb.data_ptr<float>();
  float* op = x01.data_ptr<float>();
  bool* ip = inside.data_ptr<bool>();
  const float hf = static_cast<float>(h);
  const float ext[3] = {ab[3] - ab[0], ab[4] - ab[1], ab[5] - ab[2]};
  at::parallel_for(0, P, 1024, [&](int64_t b, int64_t e) {
    for (int64_t p = b; p < e; ++p)
      for (int j = 0; j < 6; ++j) {
        bool in = true;
        for (int c = 0; c < 3; ++c) {
          const float v = xp[p * 3 + c] + (c == j % 3 ? (j < 3 ? hf : -hf) : 0.0f);
          in &= (v >= ab[c]) & (v <= ab[3 + c]);
          op[(p * 6 + j) * 3 + c] = std::clamp((v - ab[c]) / ext[c], 0.0f, 1.0f);
        }
        ip[p * 6 + j] = in;
      }
  });
  return {x01, inside};
}

// ------------------------------------------------------------ occupancy-grid update
// Mirror OccupancyGrid._select_torch and _finish_torch (tested against them).

// Draw k of a counter (a cell, a sample): murmur3's 32-bit finaliser of (5 c + k) ^ seed,
// the same for any thread count and in torch (mvgnerf/nerf/draws.py).
inline uint32_t draw32(int64_t counter, uint32_t seed, int k) {
  uint32_t h = static_cast<uint32_t>(counter * 5 + k) ^ seed;
  h ^= h >> 16;
  h *= 0x85ebca6bu;
  h ^= h >> 13;
  h *= 0xc2b2ae35u;
  h ^= h >> 16;
  return h;
}


// t [R, S]: rendering.stratified_samples(near, far, S, u) with u[ray, i] the draw 0 of
// counter ray * S + i, rounded as torch does: near + (i + u) * ((far - near) / S).
at::Tensor stratified(const at::Tensor& near, const at::Tensor& far, int64_t S, int64_t seed) {
  for (const at::Tensor* a : {&near, &far})
    TORCH_CHECK(a->device().is_cpu() && a->is_contiguous() && a->scalar_type() == at::kFloat && a->dim() == 1, "near, far must be float32 [R]");
  TORCH_CHECK(far.numel() == near.numel() && S > 0, "near and far must match, S > 0");
  const int64_t R = near.numel();
  at::Tensor t = at::empty({R, S}, near.options());
  const float *np = near.data_ptr<float>(), *fp = far.data_ptr<float>();
  float* tp = t.data_ptr<float>();
  const uint32_t sd = static_cast<uint32_t>(seed);
  const float sf = static_cast<float>(S);
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    for (int64_t ray = b; ray < e; ++ray) {
      const float step = (fp[ray] - np[ray]) / sf;
      for (int64_t i = 0; i < S; ++i) {
        const float u = static_cast<float>(draw32(ray * S + i, sd, 0) >> 8) * 0x1p-24f;
        tp[ray * S + i] = np[ray] + opaque(opaque(static_cast<float>(i) + u) * step);
      }
    }
  });
  return t;
}

constexpr int64_t kCellBlock = 4096;

// Visits cell c when draw 0 < p_uniform or (c occupied and draw 1 < p_occupied) (24-bit
// integer thresholds); a visited seen cell decays in place (occs *= decay), and those
// whose decayed value is <= skip_level are returned, ascending, with a random point in
// each (draws 2..4 as the jitter): [idx [E] int64, x [E, 3]].
std::vector<at::Tensor> occupancy_select(at::Tensor occs, const at::Tensor& binary, const at::Tensor& aabb,
                                         int64_t p_uniform, int64_t p_occupied, int64_t seed, double decay,
                                         double skip_level) {
  TORCH_CHECK(occs.device().is_cpu() && occs.is_contiguous() && occs.scalar_type() == at::kFloat, "occs must be contiguous float32");
  TORCH_CHECK(binary.is_contiguous() && binary.scalar_type() == at::kBool && binary.numel() == occs.numel(), "binary must match occs");
  TORCH_CHECK(aabb.is_contiguous() && aabb.scalar_type() == at::kFloat && aabb.numel() == 6, "aabb must be float32 [2, 3]");
  const int64_t n = occs.numel();
  const int64_t r = std::llround(std::cbrt(static_cast<double>(n)));
  TORCH_CHECK(r * r * r == n && n * 5 < (int64_t{1} << 32), "occs must hold resolution^3 cells (resolution <= 953)");
  float* op = occs.data_ptr<float>();
  const bool* bp = binary.data_ptr<bool>();
  const float* ab = aabb.data_ptr<float>();
  const uint32_t sd = static_cast<uint32_t>(seed);
  const float dec = static_cast<float>(decay), thr = static_cast<float>(skip_level);
  auto visited = [&](int64_t c) {
    return static_cast<int64_t>(draw32(c, sd, 0) >> 8) < p_uniform ||
           (bp[c] && static_cast<int64_t>(draw32(c, sd, 1) >> 8) < p_occupied);
  };
  const int64_t n_blocks = (n + kCellBlock - 1) / kCellBlock;
  std::vector<int64_t> count(n_blocks + 1, 0);
  at::parallel_for(0, n_blocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      int64_t k = 0;
      for (int64_t c = blk * kCellBlock, e = std::min(n, c + kCellBlock); c < e; ++c) {
        if (!(op[c] >= 0.0f) || !visited(c)) continue;
        op[c] *= dec;
        k += op[c] <= thr;
      }
      count[blk + 1] = k;
    }
  });
  for (int64_t blk = 0; blk < n_blocks; ++blk) count[blk + 1] += count[blk];
  const int64_t E = count[n_blocks];
  at::Tensor idx = at::empty({E}, occs.options().dtype(at::kLong));
  at::Tensor x = at::empty({E, 3}, occs.options());
  int64_t* ip = idx.data_ptr<int64_t>();
  float* xp = x.data_ptr<float>();
  const float ext[3] = {ab[3] - ab[0], ab[4] - ab[1], ab[5] - ab[2]};
  const float rf = static_cast<float>(r);
  at::parallel_for(0, n_blocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      int64_t m = count[blk];
      for (int64_t c = blk * kCellBlock, e = std::min(n, c + kCellBlock); c < e; ++c) {
        if (!(op[c] >= 0.0f) || !(op[c] <= thr) || !visited(c)) continue;
        ip[m] = c;
        const int64_t ijk[3] = {c / (r * r), (c / r) % r, c % r};
        for (int k = 0; k < 3; ++k) {
          const float jitter = static_cast<float>(draw32(c, sd, 2 + k) >> 8) * 0x1p-24f;
          // aabb0 + (ijk + jitter) / r * ext, rounded step by step as torch does
          const float u = opaque(opaque(static_cast<float>(ijk[k]) + jitter) / rf);
          xp[m * 3 + k] = ab[k] + opaque(u * ext[k]);
        }
        ++m;
      }
    }
  });
  return {idx, x};
}

// occs[idx] = max(occs[idx], sigma); returns occs > min(mean of the seen cells, threshold)
// for seen cells (occs >= 0), the mean summed in double over fixed blocks in order.
at::Tensor occupancy_finish(at::Tensor occs, const at::Tensor& idx, const at::Tensor& sigma, double threshold) {
  TORCH_CHECK(occs.device().is_cpu() && occs.is_contiguous() && occs.scalar_type() == at::kFloat, "occs must be contiguous float32");
  TORCH_CHECK(idx.is_contiguous() && idx.scalar_type() == at::kLong, "idx must be int64");
  TORCH_CHECK(sigma.is_contiguous() && sigma.scalar_type() == at::kFloat && sigma.numel() == idx.numel(), "sigma must be float32 like idx");
  const int64_t n = occs.numel(), E = idx.numel();
  float* op = occs.data_ptr<float>();
  const int64_t* ip = idx.data_ptr<int64_t>();
  const float* sp = sigma.data_ptr<float>();
  for (int64_t m = 0; m < E; ++m) TORCH_CHECK(ip[m] >= 0 && ip[m] < n, "cell index out of range");
  at::parallel_for(0, E, 4096, [&](int64_t b, int64_t e) {
    for (int64_t m = b; m < e; ++m) op[ip[m]] = std::max(op[ip[m]], sp[m]);  // idx is duplicate-free
  });
  const int64_t n_blocks = (n + kCellBlock - 1) / kCellBlock;
  std::vector<double> sums(n_blocks, 0.0);
  std::vector<int64_t> counts(n_blocks, 0);
  at::parallel_for(0, n_blocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      double s = 0.0;
      int64_t k = 0;
      for (int64_t c = blk * kCellBlock, e = std::min(n, c + kCellBlock); c < e; ++c)
        if (op[c] >= 0.0f) {
          s += op[c];
          ++k;
        }
      sums[blk] = s;
      counts[blk] = k;
    }
  });
  double total = 0.0;
  int64_t seen = 0;
  for (int64_t blk = 0; blk < n_blocks; ++blk) {
    total += sums[blk];
    seen += counts[blk];
  }
  const float level = static_cast<float>(std::min(seen > 0 ? total / static_cast<double>(seen) : 0.0, threshold));
  at::Tensor binary = at::empty({n}, occs.options().dtype(at::kBool));
  bool* bp = binary.data_ptr<bool>();
  at::parallel_for(0, n, 1 << 14, [&](int64_t b, int64_t e) {
    for (int64_t c = b; c < e; ++c) bp[c] = op[c] >= 0.0f && op[c] > level;
  });
  return binary;
}

// ------------------------------------------------------------ packed compositing
// Mirrors rendering.render_weights_packed + accumulate_packed (tested against them).
// Per ray (samples in order): tau_i = sigma_i delta_i, T_i = exp(-sum_{j<i} tau_j) (the sum
// in double), alpha_i = 1 - exp(-tau_i), w_i = T_i alpha_i; outputs C = sum w c, D = sum w t,
// A = sum w. Backward, with a_i = dL/dw_i = g_C.c_i + g_D t_i + g_A + g_w_i:
// dL/dtau_i = a_i T_{i+1} - sum_{k>i} a_k w_k (T_{i+1} = T_i - w_i), dL/dc_i = w_i g_C.

std::vector<int64_t> ray_offsets(const at::Tensor& ray, int64_t R) {
  TORCH_CHECK(ray.scalar_type() == at::kLong && ray.is_contiguous() && ray.dim() == 1, "ray indices must be int64 [N]");
  const int64_t N = ray.numel();
  const int64_t* rp = ray.data_ptr<int64_t>();
  std::vector<int64_t> off(R + 1, 0);
  for (int64_t n = 0; n < N; ++n) {
    TORCH_CHECK(rp[n] >= 0 && rp[n] < R && (n == 0 || rp[n] >= rp[n - 1]), "ray indices must be sorted and in [0, R)");
    ++off[rp[n] + 1];
  }
  for (int64_t r = 0; r < R; ++r) off[r + 1] += off[r];
  return off;
}

void check_packed(const at::Tensor& sigma, const at::Tensor& rgb, const at::Tensor& delta, const at::Tensor& t) {
  const int64_t N = sigma.numel();
  for (const at::Tensor* a : {&sigma, &rgb, &delta, &t})
    TORCH_CHECK(a->device().is_cpu() && a->is_contiguous() && a->scalar_type() == at::kFloat, "packed compositing takes contiguous float32 CPU tensors");
  TORCH_CHECK(delta.numel() == N && t.numel() == N && rgb.numel() == 3 * N, "sigma, delta, t [N] and rgb [N, 3] must match");
}

// Returns [C [R, 3], D [R], A [R], w [N], T [N]].
std::vector<at::Tensor> composite_forward(const at::Tensor& sigma, const at::Tensor& rgb, const at::Tensor& delta,
                                          const at::Tensor& t, const at::Tensor& ray, int64_t R) {
  check_packed(sigma, rgb, delta, t);
  const std::vector<int64_t> off = ray_offsets(ray, R);
  const auto opts = sigma.options();
  at::Tensor C = at::zeros({R, 3}, opts), D = at::zeros({R}, opts), A = at::zeros({R}, opts);
  at::Tensor w = at::empty_like(sigma), Tr = at::empty_like(sigma);
  const float *sp = sigma.data_ptr<float>(), *cp = rgb.data_ptr<float>(), *dp = delta.data_ptr<float>(), *tp = t.data_ptr<float>();
  float *Cp = C.data_ptr<float>(), *Dp = D.data_ptr<float>(), *Ap = A.data_ptr<float>(), *wp = w.data_ptr<float>(), *Tp = Tr.data_ptr<float>();
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r) {
      double acc = 0.0;
      float c0 = 0.0f, c1 = 0.0f, c2 = 0.0f, dd = 0.0f, aa = 0.0f;
      for (int64_t i = off[r]; i < off[r + 1]; ++i) {
        const float tau = sp[i] * dp[i];
        const float T = std::exp(-static_cast<float>(acc));
        const float wi = T * (1.0f - std::exp(-tau));
        Tp[i] = T;
        wp[i] = wi;
        c0 += wi * cp[i * 3];
        c1 += wi * cp[i * 3 + 1];
        c2 += wi * cp[i * 3 + 2];
        dd += wi * tp[i];
        aa += wi;
        acc += tau;
      }
      Cp[r * 3] = c0;
      Cp[r * 3 + 1] = c1;
      Cp[r * 3 + 2] = c2;
      Dp[r] = dd;
      Ap[r] = aa;
    }
  });
  return {C, D, A, w, Tr};
}

// Returns [dL/dsigma [N], dL/drgb [N, 3]]; g_w may be empty (no gradient into w).
std::vector<at::Tensor> composite_backward(const at::Tensor& g_C, const at::Tensor& g_D, const at::Tensor& g_A,
                                           const at::Tensor& g_w, const at::Tensor& sigma, const at::Tensor& rgb,
                                           const at::Tensor& delta, const at::Tensor& t, const at::Tensor& ray,
                                           const at::Tensor& w, const at::Tensor& Tr, int64_t R) {
  check_packed(sigma, rgb, delta, t);
  const int64_t N = sigma.numel();
  for (const at::Tensor* a : {&g_C, &g_D, &g_A, &w, &Tr})
    TORCH_CHECK(a->is_contiguous() && a->scalar_type() == at::kFloat, "gradients must be contiguous float32");
  TORCH_CHECK(g_C.numel() == 3 * R && g_D.numel() == R && g_A.numel() == R, "output gradients must be [R, 3], [R], [R]");
  const bool has_gw = g_w.numel() > 0;
  if (has_gw) TORCH_CHECK(g_w.is_contiguous() && g_w.scalar_type() == at::kFloat && g_w.numel() == N, "g_w must be [N]");
  const std::vector<int64_t> off = ray_offsets(ray, R);
  at::Tensor g_sigma = at::empty_like(sigma), g_rgb = at::empty_like(rgb);
  const float *cp = rgb.data_ptr<float>(), *dp = delta.data_ptr<float>(), *tp = t.data_ptr<float>();
  const float *gC = g_C.data_ptr<float>(), *gD = g_D.data_ptr<float>(), *gA = g_A.data_ptr<float>();
  const float *gw = has_gw ? g_w.data_ptr<float>() : nullptr, *wp = w.data_ptr<float>(), *Tp = Tr.data_ptr<float>();
  float *gs = g_sigma.data_ptr<float>(), *gc = g_rgb.data_ptr<float>();
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r) {
      const float c0 = gC[r * 3], c1 = gC[r * 3 + 1], c2 = gC[r * 3 + 2], gd = gD[r], ga = gA[r];
      double suffix = 0.0;  // sum_{k>i} a_k w_k
      for (int64_t i = off[r + 1] - 1; i >= off[r]; --i) {
        const float wi = wp[i];
        float a = c0 * cp[i * 3] + c1 * cp[i * 3 + 1] + c2 * cp[i * 3 + 2] + gd * tp[i] + ga;
        if (has_gw) a += gw[i];
        const float T_next = Tp[i] - wi;
        gs[i] = (a * T_next - static_cast<float>(suffix)) * dp[i];
        suffix += static_cast<double>(a) * wi;
        gc[i * 3] = wi * c0;
        gc[i * 3 + 1] = wi * c1;
        gc[i * 3 + 2] = wi * c2;
      }
    }
  });
  return {g_sigma, g_rgb};
}

// The packed samples whose normals the loss uses: per ray (ray [N] sorted), those with
// weight w > w_min (on rays with use[ray], if use is given), the k heaviest, heaviest
// first (ties: the earlier sample). Returns their indices [M], by ray. Mirrors the
// sort-based selection of RadianceModel._normals (tested against a per-ray loop).
at::Tensor top_weights(const at::Tensor& w, const at::Tensor& ray, int64_t R, const at::Tensor& use, double w_min,
                       int64_t k) {
  TORCH_CHECK(w.is_contiguous() && w.scalar_type() == at::kFloat && w.dim() == 1 && w.numel() == ray.numel(), "w must be float32 [N] like ray");
  const bool given = use.numel() > 0;
  if (given) TORCH_CHECK(use.is_contiguous() && use.scalar_type() == at::kBool && use.numel() == R, "use must be bool [R]");
  TORCH_CHECK(k >= 0, "k must be >= 0");
  const std::vector<int64_t> off = ray_offsets(ray, R);
  const float* wp = w.data_ptr<float>();
  const bool* up = given ? use.data_ptr<bool>() : nullptr;
  const float wm = static_cast<float>(w_min);
  std::vector<int64_t> count(R + 1, 0);
  std::vector<std::vector<int64_t>> picks(R);
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    std::vector<int64_t> cand;
    for (int64_t r = b; r < e; ++r) {
      cand.clear();
      if (given && !up[r]) continue;
      for (int64_t n = off[r]; n < off[r + 1]; ++n)
        if (wp[n] > wm) cand.push_back(n);
      const auto heavier = [&](int64_t a, int64_t c) { return wp[a] > wp[c] || (wp[a] == wp[c] && a < c); };
      const size_t m = std::min<size_t>(cand.size(), static_cast<size_t>(k));
      std::partial_sort(cand.begin(), cand.begin() + m, cand.end(), heavier);
      picks[r].assign(cand.begin(), cand.begin() + m);
      count[r + 1] = static_cast<int64_t>(m);
    }
  });
  for (int64_t r = 0; r < R; ++r) count[r + 1] += count[r];
  at::Tensor idx = at::empty({count[R]}, ray.options());
  int64_t* ip = idx.data_ptr<int64_t>();
  at::parallel_for(0, R, 256, [&](int64_t b, int64_t e) {
    for (int64_t r = b; r < e; ++r) std::copy(picks[r].begin(), picks[r].end(), ip + count[r]);
  });
  return idx;
}

}  // namespace

TORCH_LIBRARY(mvgnerf_nerf, m) {
  m.def("field_forward(Tensor x01, Tensor sh, Tensor table, Tensor res, int T, Tensor[] dens_w, Tensor[] dens_b, Tensor[] col_w, Tensor[] col_b, bool color, bool save) -> Tensor[]");
  m.def("field_backward(Tensor x01, Tensor grad_sigma, Tensor grad_rgb, Tensor sigma, Tensor rgb, Tensor[] saved, Tensor rows, Tensor table, Tensor res, int T, Tensor[] dens_w, Tensor[] dens_b, Tensor[] col_w, Tensor[] col_b, bool color) -> Tensor[]");
  m.def("hash_encode(Tensor x01, Tensor table, Tensor res, int T) -> Tensor");
  m.def("occupancy_mask(Tensor origins, Tensor dirs, Tensor t, Tensor binary, Tensor aabb) -> Tensor");
  m.def("march(Tensor origins, Tensor dirs, Tensor t, Tensor near, Tensor far, Tensor dnorm, Tensor binary, Tensor aabb, float eps, int width, Tensor table, Tensor res, int T, Tensor[] dens_w, Tensor[] dens_b, bool save) -> Tensor[]");
  m.def("composite_forward(Tensor sigma, Tensor rgb, Tensor delta, Tensor t, Tensor ray, int R) -> Tensor[]");
  m.def("composite_backward(Tensor g_C, Tensor g_D, Tensor g_A, Tensor g_w, Tensor sigma, Tensor rgb, Tensor delta, Tensor t, Tensor ray, Tensor w, Tensor T, int R) -> Tensor[]");
  m.def("top_weights(Tensor w, Tensor ray, int R, Tensor use, float w_min, int k) -> Tensor");
  m.def("fd_points(Tensor x, float h, Tensor aabb) -> Tensor[]");
  m.def("stratified(Tensor near, Tensor far, int S, int seed) -> Tensor");
  m.def("occupancy_select(Tensor(a!) occs, Tensor binary, Tensor aabb, int p_uniform, int p_occupied, int seed, float decay, float skip_level) -> Tensor[]");
  m.def("occupancy_finish(Tensor(a!) occs, Tensor idx, Tensor sigma, float threshold) -> Tensor");
  m.def("head_forward(Tensor h, Tensor sh, Tensor ray, Tensor rows, Tensor w_last, Tensor b_last, Tensor[] col_w, Tensor[] col_b) -> Tensor[]");
}

TORCH_LIBRARY_IMPL(mvgnerf_nerf, CPU, m) {
  m.impl("field_forward", &field_forward);
  m.impl("field_backward", &field_backward);
  m.impl("hash_encode", &hash_encode);
  m.impl("occupancy_mask", &occupancy_mask);
  m.impl("march", &march);
  m.impl("head_forward", &head_forward);
  m.impl("stratified", &stratified);
  m.impl("fd_points", &fd_points);
  m.impl("top_weights", &top_weights);
  m.impl("occupancy_select", &occupancy_select);
  m.impl("occupancy_finish", &occupancy_finish);
  m.impl("composite_forward", &composite_forward);
  m.impl("composite_backward", &composite_backward);
}
