// TSDF integration of one z-depth map into a dense voxel grid (torch.ops.mvgnerf_mesh).
//
// The numbers of mvgnerf/mesh/tsdf.py:integrate_torch, voxel by voxel instead of through
// [X, Y, Z] temporaries: the same float64 geometry in the same order, built with
// -ffp-contract=off, so both paths update the same voxels. Parallel over x-slabs with OpenMP.
#include <ATen/core/Tensor.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>

// tsdf, weight [X, Y, Z] and color [X, Y, Z, 3] (or empty) are updated in place.
void tsdf_integrate(
    at::Tensor tsdf,             // [X, Y, Z] float32
    at::Tensor weight,           // [X, Y, Z] float32
    at::Tensor color,            // [X, Y, Z, 3] float32, or empty
    at::Tensor depth,            // [H, W] float32 z-depth, <= 0 or non-finite = none
    at::Tensor rgb,              // [H, W, 3] float32, or empty
    at::Tensor K,                // [3, 3] float64, COLMAP's pixel convention
    at::Tensor cam_from_world,   // [3, 4] float64
    at::Tensor origin,           // [3] float64, the corner of voxel (0, 0, 0)
    double voxel,
    double trunc,
    int64_t num_threads) {
  TORCH_CHECK(tsdf.dtype() == at::kFloat && tsdf.is_contiguous() && tsdf.dim() == 3, "tsdf");
  TORCH_CHECK(weight.dtype() == at::kFloat && weight.is_contiguous() && weight.sizes() == tsdf.sizes(), "weight");
  TORCH_CHECK(depth.dtype() == at::kFloat && depth.is_contiguous() && depth.dim() == 2, "depth");
  TORCH_CHECK(K.dtype() == at::kDouble && cam_from_world.dtype() == at::kDouble && origin.dtype() == at::kDouble,
              "K, cam_from_world and origin are float64");
  const bool with_color = color.numel() > 0;
  TORCH_CHECK(!with_color || (color.dtype() == at::kFloat && color.is_contiguous() && rgb.dtype() == at::kFloat &&
                              rgb.is_contiguous() && rgb.numel() == depth.numel() * 3),
              "color and rgb");
  const int64_t X = tsdf.size(0), Y = tsdf.size(1), Z = tsdf.size(2);
  const int64_t H = depth.size(0), W = depth.size(1);
  const double* k = K.contiguous().data_ptr<double>();
  const double* P = cam_from_world.contiguous().data_ptr<double>();
  const double* o = origin.contiguous().data_ptr<double>();
  const double fx = k[0], cx = k[2], fy = k[4], cy = k[5];
  float* tp = tsdf.data_ptr<float>();
  float* wp = weight.data_ptr<float>();
  float* cp = with_color ? color.data_ptr<float>() : nullptr;
  const float* dp = depth.data_ptr<float>();
  const float* rp = with_color ? rgb.data_ptr<float>() : nullptr;

#pragma omp parallel for num_threads(num_threads) schedule(static)
  for (int64_t x = 0; x < X; ++x) {
    const double px = o[0] + (static_cast<double>(x) + 0.5) * voxel;
    for (int64_t y = 0; y < Y; ++y) {
      const double py = o[1] + (static_cast<double>(y) + 0.5) * voxel;
      // the column's camera coordinates are a + b pz: the same sums as the torch path's
      const double az = P[8] * px + P[9] * py + P[11], ax = P[0] * px + P[1] * py + P[3];
      const double ay = P[4] * px + P[5] * py + P[7];
      for (int64_t z = 0; z < Z; ++z) {
        const double pz = o[2] + (static_cast<double>(z) + 0.5) * voxel;
        const double zc = az + P[10] * pz;
        if (!(zc > 0.0)) continue;
        const double inv = 1.0 / zc;
        const double u = fx * ((ax + P[2] * pz) * inv) + cx, v = fy * ((ay + P[6] * pz) * inv) + cy;
        if (!(u >= 0.0 && u < static_cast<double>(W) && v >= 0.0 && v < static_cast<double>(H))) continue;
        const int64_t iu = static_cast<int64_t>(u), iv = static_cast<int64_t>(v);  // floor: u, v >= 0
        const double d = dp[iv * W + iu];
        if (!(d > 0.0) || !std::isfinite(d)) continue;
        const double sdf_z = d - zc;
        if (!(sdf_z > -trunc)) continue;  // |r| >= 1: the sdf is no larger
        const double ru = (static_cast<double>(iu) + 0.5 - cx) / fx, rv = (static_cast<double>(iv) + 0.5 - cy) / fy;
        const double sdf = sdf_z * std::sqrt(1.0 + ru * ru + rv * rv);
        if (!(sdf > -trunc)) continue;
        const float f = static_cast<float>(std::fmin(1.0, sdf / trunc));
        const int64_t i = (x * Y + y) * Z + z;
        const float w = wp[i];
        tp[i] = (tp[i] * w + f) / (w + 1.0f);
        if (with_color) {
          for (int c = 0; c < 3; ++c) cp[i * 3 + c] = (cp[i * 3 + c] * w + rp[(iv * W + iu) * 3 + c]) / (w + 1.0f);
        }
        wp[i] = w + 1.0f;
      }
    }
  }
}

TORCH_LIBRARY(mvgnerf_mesh, m) {
  m.def("tsdf_integrate(Tensor(a!) tsdf, Tensor(b!) weight, Tensor(c!) color, Tensor depth, Tensor rgb, Tensor K, "
        "Tensor cam_from_world, Tensor origin, float voxel, float trunc, int num_threads) -> ()");
}

TORCH_LIBRARY_IMPL(mvgnerf_mesh, CPU, m) { m.impl("tsdf_integrate", &tsdf_integrate); }
