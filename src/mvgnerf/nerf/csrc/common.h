// Shared by every op of the fast field's CPU kernel (one file per op, as nerf/ops/):
// includes, the AVX2 switch, and helpers more than one op uses.
// Conventions (nerf/ops/__init__.py): contiguous float32 CPU tensors; packed samples are
// flat [N] arrays grouped by ray (ray [N] int64, non-decreasing); ray r's candidates
// are row r of a [R, S] array; points inside the field's box as x01 in [0, 1]^3.
#pragma once

#include <ATen/Parallel.h>
#include <ATen/core/List.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <vector>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#define MVG_AVX2 1
#endif

namespace mvgnerf_nerf {

inline std::vector<at::Tensor> check_list(const c10::List<at::Tensor>& list) {
  std::vector<at::Tensor> v;
  for (const at::Tensor& t : list) v.push_back(t);
  return v;
}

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

// Offsets [R + 1] of each ray's packed samples (ray [N] sorted, in [0, R)).
inline std::vector<int64_t> ray_offsets(const at::Tensor& ray, int64_t R) {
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

}  // namespace mvgnerf_nerf
