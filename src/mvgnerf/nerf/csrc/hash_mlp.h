// The hash-grid MLP of the `fast` field: multiresolution hash encoding + density MLP +
// colour MLP, in blocks of samples that stay in cache (the building blocks; the ops are
// in hash_mlp.cpp). Mirrors mvgnerf/nerf/ops/hash_mlp.py (the reference it is tested
// against):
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
#pragma once

#include <ATen/core/ivalue.h>

#include "common.h"

namespace mvgnerf_nerf {

constexpr uint32_t kP1 = 2654435761u;
constexpr uint32_t kP2 = 805459861u;
constexpr int kBlock = 128;
constexpr float kMaxLogSigma = 15.0f;
inline const float kMaxSigma = std::exp(kMaxLogSigma);  // sigma on the clamp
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

inline Grid make_grid(const at::Tensor& table, const at::Tensor& res, int64_t T) {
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


inline void check_table(const at::Tensor& table, const at::Tensor& res, int64_t T) {
  TORCH_CHECK(table.device().is_cpu(), "the fused field kernel runs on the CPU");
  TORCH_CHECK(table.dim() == 2 && table.is_contiguous() && table.scalar_type() == at::kFloat, "table must be contiguous float32 [L*T, F]");
  TORCH_CHECK(res.scalar_type() == at::kLong && res.is_contiguous(), "res must be int64");
  TORCH_CHECK((T & (T - 1)) == 0, "hash table size must be a power of two");
  TORCH_CHECK(table.size(0) == res.numel() * T, "table rows must be L * T");
}

inline void check_grid(const at::Tensor& x01, const at::Tensor& table, const at::Tensor& res, int64_t T) {
  TORCH_CHECK(x01.device().is_cpu(), "the fused field kernel runs on the CPU");
  TORCH_CHECK(x01.dim() == 2 && x01.size(1) == 3 && x01.is_contiguous() && x01.scalar_type() == at::kFloat, "x01 must be contiguous float32 [N, 3]");
  check_table(table, res, T);
}

// rows [N] int64, each in [0, E): the row of each sample in a store of E rows.
inline const int64_t* check_rows(const at::Tensor& rows, int64_t E) {
  TORCH_CHECK(rows.scalar_type() == at::kLong && rows.is_contiguous() && rows.dim() == 1, "rows must be int64 [N]");
  const int64_t* rp = rows.data_ptr<int64_t>();
  for (int64_t n = 0; n < rows.numel(); ++n) TORCH_CHECK(rp[n] >= 0 && rp[n] < E, "row index out of range");
  return rp;
}

// out[b, :] = src[rows[b], :] for b < B (width cols).
inline void gather_rows(const float* src, int64_t cols, const int64_t* rows, int B, float* out) {
  for (int b = 0; b < B; ++b) std::copy(src + rows[b] * cols, src + (rows[b] + 1) * cols, out + b * cols);
}

inline int max_width(const MLP& a, const MLP* b) {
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
// inputs of every layer are kept there, row-major [N, in_l], else only in scratch (a
// null density pointer: that layer's only in scratch).
void field_forward_into(const Grid& grid, const MLP& dens, const MLP* col, const float* xp, int64_t N,
                        const float* shp, int64_t SH, float* sp, float* rp, const std::vector<float*>& save_ptrs);

// The density half of the field (hash grid + density MLP) as one object, built by the
// field (FastField.density_evaluator): what the march evaluates, without knowing the
// field's layers. evaluate() writes sigma [N] of x01 [N, 3] and, with save (one pointer
// per entry of saved_widths()), the activations head_forward / field_backward reuse.
struct DensityField : torch::CustomClassHolder {
  at::Tensor table, res;
  int64_t T;
  std::vector<at::Tensor> weights, biases;
  Grid grid;
  MLP mlp;

  DensityField(at::Tensor table, at::Tensor res, int64_t T, std::vector<at::Tensor> weights,
               std::vector<at::Tensor> biases);
  std::vector<int64_t> saved_widths() const;
  void evaluate(const float* x01, int64_t N, float* sigma, const std::vector<float*>& save) const;
};

}  // namespace mvgnerf_nerf
