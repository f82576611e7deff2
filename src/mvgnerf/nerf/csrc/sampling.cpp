// The sampler's candidates (nerf/ops/sampling.py): stratified samples with counter-based
// draws, the same for any thread count and in torch.
#include "ops.h"

namespace mvgnerf_nerf {

// t [R, S]: rendering.stratified_samples(near, far, S, u) with u[ray, i] the draw 0 of
// counter ray * S + i, rounded as torch does: near + (i + u) * ((far - near) / S).
at::Tensor stratified(const at::Tensor& near, const at::Tensor& far, int64_t S, int64_t seed) {
  for (const at::Tensor* a : {&near, &far})
    TORCH_CHECK(a->device().is_cpu() && a->is_contiguous() && a->scalar_type() == at::kFloat && a->dim() == 1, "near, far must be float32 [R]");
  TORCH_CHECK(far.numel() == near.numel() && S > 0, "near and far must match, S > 0");
  const int64_t R = near.numel();
  at::Tensor t = at::empty({R, S}, near.options());
  const float *np = near.data_ptr<float>(), *fp = far.data_ptr<float>();
  float* tp = t.data_ptr<float>();
  const uint32_t sd = static_cast<uint32_t>(seed);
  const float sf = static_cast<float>(S);
  at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
    for (int64_t ray = b; ray < e; ++ray) {
      const float step = (fp[ray] - np[ray]) / sf;
      for (int64_t i = 0; i < S; ++i) {
        const float u = static_cast<float>(draw32(ray * S + i, sd, 0) >> 8) * 0x1p-24f;
        tp[ray * S + i] = np[ray] + opaque(opaque(static_cast<float>(i) + u) * step);
      }
    }
  });
  return t;
}

}  // namespace mvgnerf_nerf
