// The normals' ops (nerf/ops/normals.py): which packed samples get a normal (each ray's
// heaviest), and the six central-difference points of each.
#include "ops.h"

namespace mvgnerf_nerf {

// The packed samples whose normals the loss uses: per ray (ray [N] sorted), those with
// weight w > w_min (on rays with use[ray], if use is given), the k heaviest, heaviest
// first (ties: the earlier sample). Returns their indices [M], by ray. Mirrors the
// sort-based top_weights_torch (ops/normals.py; both tested against a per-ray loop).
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

// The six points x +- h e_k of each x [P, 3], point-major (row 6 p + j; j = 0..2: +h e_j,
// 3..5: -h e_j), mapped to the box: [x01 [6P, 3] clamped to [0, 1], inside [6P] bool].
// Mirrors fd_points_torch (ops/normals.py).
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

}  // namespace mvgnerf_nerf
