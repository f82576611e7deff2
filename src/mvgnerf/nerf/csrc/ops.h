// Every op of the fast field's kernel, as register.cpp exposes it (torch.ops.mvgnerf_nerf).
// One file per op family, mirroring nerf/ops/: hash_mlp, march, occupancy, composite,
// normals, sampling.
#pragma once

#include "hash_mlp.h"

namespace mvgnerf_nerf {

// hash_mlp.cpp
std::vector<at::Tensor> field_forward(const at::Tensor& x01, const at::Tensor& sh, const at::Tensor& table,
                                      const at::Tensor& res, int64_t T, const c10::List<at::Tensor>& dens_w,
                                      const c10::List<at::Tensor>& dens_b, const c10::List<at::Tensor>& col_w,
                                      const c10::List<at::Tensor>& col_b, bool color, bool save);
std::vector<at::Tensor> head_forward(const at::Tensor& h, const at::Tensor& sh, const at::Tensor& ray,
                                     const at::Tensor& rows, const at::Tensor& w_last, const at::Tensor& b_last,
                                     const c10::List<at::Tensor>& col_w, const c10::List<at::Tensor>& col_b);
std::vector<at::Tensor> field_backward(const at::Tensor& x01, const at::Tensor& grad_sigma, const at::Tensor& grad_rgb,
                                       const at::Tensor& sigma, const at::Tensor& rgb,
                                       const c10::List<at::Tensor>& saved_list, const at::Tensor& rows,
                                       const at::Tensor& table, const at::Tensor& res, int64_t T,
                                       const c10::List<at::Tensor>& dens_w, const c10::List<at::Tensor>& dens_b,
                                       const c10::List<at::Tensor>& col_w, const c10::List<at::Tensor>& col_b,
                                       bool color);
at::Tensor hash_encode(const at::Tensor& x01, const at::Tensor& table, const at::Tensor& res, int64_t T);

// march.cpp
std::vector<at::Tensor> march(const at::Tensor& origins, const at::Tensor& dirs, const at::Tensor& t,
                              const at::Tensor& near, const at::Tensor& far, const at::Tensor& dnorm,
                              const at::Tensor& binary, const at::Tensor& aabb,
                              const c10::intrusive_ptr<DensityField>& density, double eps, int64_t width, int64_t save);

// occupancy.cpp
at::Tensor occupancy_mask(const at::Tensor& origins, const at::Tensor& dirs, const at::Tensor& t,
                          const at::Tensor& binary, const at::Tensor& aabb);
std::vector<at::Tensor> occupancy_select(at::Tensor occs, const at::Tensor& binary, const at::Tensor& aabb,
                                         int64_t p_uniform, int64_t p_occupied, int64_t seed, double decay,
                                         double skip_level);
at::Tensor occupancy_finish(at::Tensor occs, const at::Tensor& idx, const at::Tensor& sigma, double threshold);

// composite.cpp
std::vector<at::Tensor> composite_forward(const at::Tensor& sigma, const at::Tensor& rgb, const at::Tensor& delta,
                                          const at::Tensor& t, const at::Tensor& ray, int64_t R);
std::vector<at::Tensor> composite_backward(const at::Tensor& g_C, const at::Tensor& g_D, const at::Tensor& g_A,
                                           const at::Tensor& g_w, const at::Tensor& sigma, const at::Tensor& rgb,
                                           const at::Tensor& delta, const at::Tensor& t, const at::Tensor& ray,
                                           const at::Tensor& w, const at::Tensor& Tr, int64_t R);

// normals.cpp
at::Tensor top_weights(const at::Tensor& w, const at::Tensor& ray, int64_t R, const at::Tensor& use, double w_min,
                       int64_t k);
std::vector<at::Tensor> fd_points(const at::Tensor& x, double h, const at::Tensor& aabb);

// sampling.cpp
at::Tensor stratified(const at::Tensor& near, const at::Tensor& far, int64_t S, int64_t seed);

}  // namespace mvgnerf_nerf
