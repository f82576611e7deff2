// The occupancy grid's point test, shared by occupancy_mask (occupancy.cpp) and the
// march (march.cpp). Mirrors occupancy_query_torch (ops/occupancy.py).
#pragma once

#include "common.h"

namespace mvgnerf_nerf {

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

inline void check_rays(const at::Tensor& origins, const at::Tensor& dirs, const at::Tensor& t, const at::Tensor& aabb) {
  for (const at::Tensor* a : {&origins, &dirs, &t, &aabb})
    TORCH_CHECK(a->device().is_cpu() && a->is_contiguous() && a->scalar_type() == at::kFloat, "sampler ops take contiguous float32 CPU tensors");
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3 && dirs.sizes() == origins.sizes(), "origins, directions must be [R, 3]");
  TORCH_CHECK(t.dim() == 2 && t.size(0) == origins.size(0), "t must be [R, S]");
  TORCH_CHECK(aabb.numel() == 6, "aabb must be [2, 3]");
}

}  // namespace mvgnerf_nerf
