// The occupancy grid's ops (nerf/ops/occupancy.py): the point test of a ray's samples,
// and the EMA update's two halves around the density evaluation (select the visited
// cells and a point in each; fold the new densities in and threshold). Mirrors
// ops/occupancy.py: occupancy_mask_torch, occupancy_select_torch, occupancy_finish_torch
// (tested against them).
#include "occupancy.h"

#include "ops.h"

namespace mvgnerf_nerf {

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

constexpr int64_t kCellBlock = 4096;  // cells per parallel block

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
}  // namespace mvgnerf_nerf
