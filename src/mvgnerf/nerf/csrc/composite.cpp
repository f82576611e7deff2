// Packed compositing (nerf/ops/composite.py), forward and backward in one pass each.
// Mirrors composite_packed_torch: rendering.render_weights_packed + accumulate_packed.
// Per ray (samples in order): tau_i = sigma_i delta_i, T_i = exp(-sum_{j<i} tau_j) (the sum
// in double), alpha_i = 1 - exp(-tau_i), w_i = T_i alpha_i; outputs C = sum w c, D = sum w t,
// A = sum w. Backward, with a_i = dL/dw_i = g_C.c_i + g_D t_i + g_A + g_w_i:
// dL/dtau_i = a_i T_{i+1} - sum_{k>i} a_k w_k (T_{i+1} = T_i - w_i), dL/dc_i = w_i g_C.
#include "ops.h"

namespace mvgnerf_nerf {
namespace {

void check_packed(const at::Tensor& sigma, const at::Tensor& rgb, const at::Tensor& delta, const at::Tensor& t) {
  const int64_t N = sigma.numel();
  for (const at::Tensor* a : {&sigma, &rgb, &delta, &t})
    TORCH_CHECK(a->device().is_cpu() && a->is_contiguous() && a->scalar_type() == at::kFloat, "packed compositing takes contiguous float32 CPU tensors");
  TORCH_CHECK(delta.numel() == N && t.numel() == N && rgb.numel() == 3 * N, "sigma, delta, t [N] and rgb [N, 3] must match");
}

}  // namespace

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

}  // namespace mvgnerf_nerf
