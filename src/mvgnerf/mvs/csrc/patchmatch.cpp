// PatchMatch's CPU kernels: the plane cost and the geometric term (torch.ops.mvgnerf_mvs).
//
// plane_costs computes the numbers of mvgnerf/mvs/cost.py:plane_costs_torch,
// reprojection_errors those of mvgnerf/mvs/geometry.py:reprojection_error, each window
// in registers instead of [N, V, S] temporaries. Parallel over hypotheses with OpenMP.
// Built by mvgnerf/ext.py with -O3 -fopenmp -fno-math-errno -ffp-contract=off and no -mfma:
// the compiler contracts no a*b+c, so the costs do not depend on the CPU having FMA.
#include <ATen/core/Tensor.h>
#include <ATen/ops/full.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>

// An AVX2 build of the cost beside the baseline one, picked at load time by the CPU
// (GCC/clang function multi-versioning): the same operations without FMA, so the same
// costs on every CPU.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(MVGNERF_NO_CLONES)
#define KERNEL_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define KERNEL_CLONES
#endif

// Costs [V, N] of N plane hypotheses; see mvgnerf/mvs/cost.py for the definition.
KERNEL_CLONES
at::Tensor plane_costs(
    at::Tensor src,        // [V, Hm, Wm] float32 grey sources
    at::Tensor src_sizes,  // [V, 2] int64 (W, H)
    at::Tensor A,          // [V, 3, 3] float32  K_s R K_r^-1
    at::Tensor b,          // [V, 3]  float32    K_s t
    at::Tensor K_inv,      // [3, 3]  float32
    at::Tensor offsets,    // [S, 2]  float32 (dx, dy)
    at::Tensor weights,    // [HW, S] float32
    at::Tensor wrc,        // [HW, S] float32
    at::Tensor var_ref,    // [HW]    float32
    at::Tensor pix,        // [N] int64
    at::Tensor depth,      // [N] float32
    at::Tensor normal,     // [N, 3] float32
    int64_t width,
    double min_var,
    double max_cost,
    int64_t num_threads) {
  TORCH_CHECK(src.dtype() == at::kFloat && src.is_contiguous() && src.dim() == 3, "src");
  TORCH_CHECK(pix.dtype() == at::kLong && pix.is_contiguous(), "pix");
  const int64_t V = src.size(0), Hm = src.size(1), Wm = src.size(2);
  const int64_t S = offsets.size(0), N = pix.size(0);
  auto out = at::full({V, N}, max_cost, src.options());
  const float* srcp = src.data_ptr<float>();
  const int64_t* sizes = src_sizes.data_ptr<int64_t>();
  const float* Ap = A.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  const float* Ki = K_inv.data_ptr<float>();
  const float* off = offsets.data_ptr<float>();
  const float* wp = weights.data_ptr<float>();
  const float* wrcp = wrc.data_ptr<float>();
  const float* varp = var_ref.data_ptr<float>();
  const int64_t* pixp = pix.data_ptr<int64_t>();
  const float* dp = depth.data_ptr<float>();
  const float* np_ = normal.data_ptr<float>();
  float* outp = out.data_ptr<float>();
  const float minv = (float)min_var, maxc = (float)max_cost, min_hz = 1e-6f;
  constexpr int64_t kMaxS = 1024;  // radius 15 at step 1
  TORCH_CHECK(S <= kMaxS, "plane_costs: at most 1024 window samples ((2 window_radius / window_step + 1)^2)");
  float offx[kMaxS], offy[kMaxS];
  for (int64_t s = 0; s < S; ++s) { offx[s] = off[2 * s]; offy[s] = off[2 * s + 1]; }

  // Dynamic scheduling: on a shared machine a descheduled thread must not hold up the others.
#pragma omp parallel for schedule(dynamic, 256) num_threads((int)std::max<int64_t>(num_threads, 1))
  for (int64_t k = 0; k < N; ++k) {
    {
      const int64_t p = pixp[k];
      const float u = (float)(p % width) + 0.5f, v = (float)(p / width) + 0.5f;
      const float z = dp[k];
      const float nx = np_[3 * k], ny = np_[3 * k + 1], nz = np_[3 * k + 2];
      const float rx = Ki[0] * u + Ki[1] * v + Ki[2];
      const float ry = Ki[3] * u + Ki[4] * v + Ki[5];
      const float rz = Ki[6] * u + Ki[7] * v + Ki[8];
      const float ndr = nx * rx + ny * ry + nz * rz;
      const float vr = varp[p];
      if (!(z > 0.f) || !(ndr < -1e-6f) || !(vr >= minv)) continue;
      const float den = z * ndr;
      // g = K^-T n / (z n.r)
      const float gx = (Ki[0] * nx + Ki[3] * ny + Ki[6] * nz) / den;
      const float gy = (Ki[1] * nx + Ki[4] * ny + Ki[7] * nz) / den;
      const float gz = (Ki[2] * nx + Ki[5] * ny + Ki[8] * nz) / den;
      const float* wk = wp + p * S;
      const float* ck = wrcp + p * S;
      for (int64_t vi = 0; vi < V; ++vi) {
        const float* a = Ap + 9 * vi;
        const float* bb = bp + 3 * vi;
        float Hm_[9];
        const float g[3] = {gx, gy, gz};
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) Hm_[3 * r + c] = a[3 * r + c] + bb[r] * g[c];
        const float h0x = Hm_[0] * u + Hm_[1] * v + Hm_[2];
        const float h0y = Hm_[3] * u + Hm_[4] * v + Hm_[5];
        const float h0z = Hm_[6] * u + Hm_[7] * v + Hm_[8];
        const int64_t Wv = sizes[2 * vi], Hv = sizes[2 * vi + 1];
        if (!(h0z > min_hz)) continue;
        const float uc = h0x / h0z, vc = h0y / h0z;
        if (!(uc >= 0.f && uc < (float)Wv && vc >= 0.f && vc < (float)Hv)) continue;
        const float* img = srcp + vi * Hm * Wm;
        const float xmax = (float)(Wv - 1), ymax = (float)(Hv - 1);
        // Coordinates of every sample first (a loop the compiler vectorises), then the
        // gathers; the same operations in the same order as the one-pass loop.
        float fxs[kMaxS], fys[kMaxS];
        int32_t i00[kMaxS], sx[kMaxS], sy[kMaxS];
        int bad = 0;
        const int32_t wm = (int32_t)Wm, wv1 = (int32_t)Wv - 1, hv1 = (int32_t)Hv - 1;
        for (int64_t s = 0; s < S; ++s) {
          const float dx = offx[s], dy = offy[s];
          const float hz = h0z + dx * Hm_[6] + dy * Hm_[7];
          bad |= !(hz > min_hz);
          const float hx = h0x + dx * Hm_[0] + dy * Hm_[1];
          const float hy = h0y + dx * Hm_[3] + dy * Hm_[4];
          const float inv = 1.f / hz;
          float x = hx * inv - 0.5f, y = hy * inv - 0.5f;
          // x > 0 ? x : 0 also maps NaN (hz = 0 of a bad window, whose values are not used)
          // to 0: the conversion below must see a finite value
          x = std::min(x > 0.f ? x : 0.f, xmax);
          y = std::min(y > 0.f ? y : 0.f, ymax);
          const int32_t x0 = (int32_t)x, y0 = (int32_t)y;
          fxs[s] = x - (float)x0;
          fys[s] = y - (float)y0;
          i00[s] = y0 * wm + x0;
          sx[s] = (x0 < wv1) ? 1 : 0;
          sy[s] = (y0 < hv1) ? wm : 0;
        }
        if (bad) continue;
        float sw = 0.f, sww = 0.f, swr = 0.f;
        for (int64_t s = 0; s < S; ++s) {
          const float* r0 = img + i00[s];
          const float* r1 = r0 + sy[s];
          const float fx = fxs[s], fy = fys[s];
          const float top = r0[0] + fx * (r0[sx[s]] - r0[0]);
          const float bot = r1[0] + fx * (r1[sx[s]] - r1[0]);
          const float val = top + fy * (bot - top);
          const float wv = wk[s] * val;
          sw += wv;
          sww += wv * val;
          swr += ck[s] * val;
        }
        const float vs = sww - sw * sw;
        if (!(vs >= minv)) continue;
        float cost = 1.f - swr / std::sqrt(vr * vs);
        cost = std::min(std::max(cost, 0.f), maxc);
        outp[vi * N + k] = cost;
      }
    }
  }
  return out;
}

// Forward-backward reprojection errors [V, N] (px), capped at max_error; see
// mvgnerf/mvs/geometry.py:reprojection_error. With p~ the reference pixel:
//   h_s = z A p~ + b (source pixel), z_src = source depth at the nearest pixel,
//   h_r = z_src B [u_s, v_s, 1] - c (back in the reference), error = |h_r.xy / h_r.z - p|.
at::Tensor reprojection_errors(
    at::Tensor src_depth,  // [V, Hm, Wm] float32, 0 = none
    at::Tensor src_sizes,  // [V, 2] int64 (W, H)
    at::Tensor A,          // [V, 3, 3] K_s R K_r^-1
    at::Tensor b,          // [V, 3]    K_s t
    at::Tensor B,          // [V, 3, 3] K_r R^T K_s^-1
    at::Tensor c,          // [V, 3]    K_r R^T t
    at::Tensor pix,        // [N] int64
    at::Tensor depth,      // [N] float32
    int64_t width,
    double max_error,
    int64_t num_threads) {
  TORCH_CHECK(src_depth.dtype() == at::kFloat && src_depth.is_contiguous() && src_depth.dim() == 3, "src_depth");
  const int64_t V = src_depth.size(0), Hm = src_depth.size(1), Wm = src_depth.size(2), N = pix.size(0);
  const float maxe = (float)max_error;
  auto out = at::full({V, N}, max_error, src_depth.options());
  const float* dmap = src_depth.data_ptr<float>();
  const int64_t* sizes = src_sizes.data_ptr<int64_t>();
  const float* Ap = A.data_ptr<float>();
  const float* bp = b.data_ptr<float>();
  const float* Bp = B.data_ptr<float>();
  const float* cp = c.data_ptr<float>();
  const int64_t* pixp = pix.data_ptr<int64_t>();
  const float* dp = depth.data_ptr<float>();
  float* outp = out.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 1024) num_threads((int)std::max<int64_t>(num_threads, 1))
  for (int64_t k = 0; k < N; ++k) {
    const int64_t p = pixp[k];
    const float u = (float)(p % width) + 0.5f, v = (float)(p / width) + 0.5f, z = dp[k];
    for (int64_t vi = 0; vi < V; ++vi) {
      const float* a = Ap + 9 * vi;
      const float* bb = bp + 3 * vi;
      const float hz = z * (a[6] * u + a[7] * v + a[8]) + bb[2];
      if (!(hz > 1e-6f)) continue;
      const float us = (z * (a[0] * u + a[1] * v + a[2]) + bb[0]) / hz;
      const float vs = (z * (a[3] * u + a[4] * v + a[5]) + bb[1]) / hz;
      const int64_t Wv = sizes[2 * vi], Hv = sizes[2 * vi + 1];
      if (!(us >= 0.f && us < (float)Wv && vs >= 0.f && vs < (float)Hv)) continue;
      const int64_t col = std::min((int64_t)us, Wm - 1), row = std::min((int64_t)vs, Hm - 1);
      const float zs = dmap[(vi * Hm + row) * Wm + col];
      if (!(zs > 0.f)) continue;
      const float* m = Bp + 9 * vi;
      const float* cc = cp + 3 * vi;
      const float rz = zs * (m[6] * us + m[7] * vs + m[8]) - cc[2];
      if (!(rz > 1e-6f)) continue;
      const float du = (zs * (m[0] * us + m[1] * vs + m[2]) - cc[0]) / rz - u;
      const float dv = (zs * (m[3] * us + m[4] * vs + m[5]) - cc[1]) / rz - v;
      outp[vi * N + k] = std::min(std::sqrt(du * du + dv * dv), maxe);
    }
  }
  return out;
}

TORCH_LIBRARY(mvgnerf_mvs, m) {
  m.def("plane_costs(Tensor src, Tensor src_sizes, Tensor A, Tensor b, Tensor K_inv, Tensor offsets, Tensor weights, Tensor wrc, Tensor var_ref, Tensor pix, Tensor depth, Tensor normal, int width, float min_var, float max_cost, int num_threads) -> Tensor");
  m.def("reprojection_errors(Tensor src_depth, Tensor src_sizes, Tensor A, Tensor b, Tensor B, Tensor c, Tensor pix, Tensor depth, int width, float max_error, int num_threads) -> Tensor");
}

TORCH_LIBRARY_IMPL(mvgnerf_mvs, CPU, m) {
  m.impl("plane_costs", &plane_costs);
  m.impl("reprojection_errors", &reprojection_errors);
}
