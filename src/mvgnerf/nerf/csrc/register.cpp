// The kernel's one registration: every op of ops.h and the DensityField class, in
// torch.ops.mvgnerf_nerf / torch.classes.mvgnerf_nerf (one TU, so the class exists before
// the schemas that name it).
#include <torch/custom_class.h>
#include <torch/library.h>

#include "ops.h"

using namespace mvgnerf_nerf;

TORCH_LIBRARY(mvgnerf_nerf, m) {
  m.class_<DensityField>("DensityField")
      .def(torch::init<at::Tensor, at::Tensor, int64_t, std::vector<at::Tensor>, std::vector<at::Tensor>>())
      .def("saved_widths", &DensityField::saved_widths);
  m.def("field_forward(Tensor x01, Tensor sh, Tensor table, Tensor res, int T, Tensor[] dens_w, Tensor[] dens_b, Tensor[] col_w, Tensor[] col_b, bool color, bool save) -> Tensor[]");
  m.def("field_backward(Tensor x01, Tensor grad_sigma, Tensor grad_rgb, Tensor sigma, Tensor rgb, Tensor[] saved, Tensor rows, Tensor table, Tensor res, int T, Tensor[] dens_w, Tensor[] dens_b, Tensor[] col_w, Tensor[] col_b, bool color) -> Tensor[]");
  m.def("hash_encode(Tensor x01, Tensor table, Tensor res, int T) -> Tensor");
  m.def("head_forward(Tensor h, Tensor sh, Tensor ray, Tensor rows, Tensor w_last, Tensor b_last, Tensor[] col_w, Tensor[] col_b) -> Tensor[]");
  m.def("march(Tensor origins, Tensor dirs, Tensor t, Tensor near, Tensor far, Tensor dnorm, Tensor binary, Tensor aabb, __torch__.torch.classes.mvgnerf_nerf.DensityField density, float eps, int width, int save) -> Tensor[]");
  m.def("occupancy_mask(Tensor origins, Tensor dirs, Tensor t, Tensor binary, Tensor aabb) -> Tensor");
  m.def("occupancy_select(Tensor(a!) occs, Tensor binary, Tensor aabb, int p_uniform, int p_occupied, int seed, float decay, float skip_level) -> Tensor[]");
  m.def("occupancy_finish(Tensor(a!) occs, Tensor idx, Tensor sigma, float threshold) -> Tensor");
  m.def("composite_forward(Tensor sigma, Tensor rgb, Tensor delta, Tensor t, Tensor ray, int R) -> Tensor[]");
  m.def("composite_backward(Tensor g_C, Tensor g_D, Tensor g_A, Tensor g_w, Tensor sigma, Tensor rgb, Tensor delta, Tensor t, Tensor ray, Tensor w, Tensor T, int R) -> Tensor[]");
  m.def("top_weights(Tensor w, Tensor ray, int R, Tensor use, float w_min, int k) -> Tensor");
  m.def("fd_points(Tensor x, float h, Tensor aabb) -> Tensor[]");
  m.def("stratified(Tensor near, Tensor far, int S, int seed) -> Tensor");
}

TORCH_LIBRARY_IMPL(mvgnerf_nerf, CPU, m) {
  m.impl("field_forward", &field_forward);
  m.impl("field_backward", &field_backward);
  m.impl("hash_encode", &hash_encode);
  m.impl("head_forward", &head_forward);
  m.impl("march", &march);
  m.impl("occupancy_mask", &occupancy_mask);
  m.impl("occupancy_select", &occupancy_select);
  m.impl("occupancy_finish", &occupancy_finish);
  m.impl("composite_forward", &composite_forward);
  m.impl("composite_backward", &composite_backward);
  m.impl("top_weights", &top_weights);
  m.impl("fd_points", &fd_points);
  m.impl("stratified", &stratified);
}
