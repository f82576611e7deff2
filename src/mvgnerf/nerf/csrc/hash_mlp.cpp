// The hash-grid MLP ops (nerf/ops/hash_mlp.py): field_forward, head_forward,
// field_backward, hash_encode, and the DensityField the march evaluates.
#include "hash_mlp.h"

#include "ops.h"

namespace mvgnerf_nerf {

void field_forward_into(const Grid& grid, const MLP& dens, const MLP* col, const float* xp, int64_t N,
                        const float* shp, int64_t SH, float* sp, float* rp, const std::vector<float*>& save_ptrs) {
  const int W = max_width(dens, col);
  const bool color = col != nullptr, save = !save_ptrs.empty();
  const int G = dens.out.back();
  const int64_t LF = grid.L * grid.F;
  const int64_t n_blocks = (N + kBlock - 1) / kBlock;

  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    const size_t nd = dens.layers(), nc = color ? col->layers() : 0;
    std::vector<float> scratch(static_cast<size_t>(kBlock) * W * (nd + nc + 2));
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t n0 = blk * kBlock;
      const int B = static_cast<int>(std::min<int64_t>(kBlock, N - n0));
      std::vector<float*> din(nd), cin(nc);
      float* s = scratch.data();
      for (size_t l = 0; l < nd; ++l) {
        din[l] = save && save_ptrs[l] ? save_ptrs[l] + n0 * dens.in[l] : s;  // null: not saved
        s += static_cast<int64_t>(kBlock) * W;
      }
      for (size_t l = 0; l < nc; ++l) {
        cin[l] = save ? save_ptrs[nd + l] + n0 * col->in[l] : s;
        s += static_cast<int64_t>(kBlock) * W;
      }
      float* gbuf = s;
      s += static_cast<int64_t>(kBlock) * W;
      float* rawc = s;
      encode_block(grid, xp + n0 * 3, B, din[0], LF);
      // without colour only g[:, 0] is needed: the first 8 output columns
      const int gcols = color ? dens.outp.back() : 8;
      mlp_fwd(dens, B, din, gbuf, gcols, gcols);
      for (int b = 0; b < B; ++b) sp[n0 + b] = std::exp(std::min(gbuf[b * gcols], kMaxLogSigma));
      if (color) {
        const int CI = col->in[0], R = col->outp.back();
        for (int b = 0; b < B; ++b) {
          float* ci = cin[0] + static_cast<int64_t>(b) * CI;
          for (int k = 0; k < G; ++k) ci[k] = gbuf[b * gcols + k];
          for (int k = 0; k < SH; ++k) ci[G + k] = shp[(n0 + b) * SH + k];
        }
        mlp_fwd(*col, B, cin, rawc, R, R);
        for (int b = 0; b < B; ++b)
          for (int k = 0; k < 3; ++k) rp[(n0 + b) * 3 + k] = 1.0f / (1.0f + std::exp(-rawc[b * R + k]));
      }
    }
  });
}

// Returns [sigma [N], rgb [N, 3] (or empty), saved activations...]. With save=false
// nothing is saved (inference). Saved: the input of every density layer, then the input

DensityField::DensityField(at::Tensor table_, at::Tensor res_, int64_t T_, std::vector<at::Tensor> weights_,
                           std::vector<at::Tensor> biases_)
    : table((check_table(table_, res_, T_), table_)), res(res_), T(T_), weights(std::move(weights_)),
      biases(std::move(biases_)), grid(make_grid(table, res, T)), mlp(weights, biases) {
  TORCH_CHECK(mlp.in[0] == grid.L * grid.F, "density MLP input must be L*F");
}

std::vector<int64_t> DensityField::saved_widths() const { return {mlp.in.begin(), mlp.in.end()}; }

void DensityField::evaluate(const float* x01, int64_t N, float* sigma, const std::vector<float*>& save) const {
  field_forward_into(grid, mlp, nullptr, x01, N, nullptr, 0, sigma, nullptr, save);
}

std::vector<at::Tensor> field_forward(const at::Tensor& x01, const at::Tensor& sh, const at::Tensor& table,
                                      const at::Tensor& res, int64_t T, const c10::List<at::Tensor>& dens_w,
                                      const c10::List<at::Tensor>& dens_b, const c10::List<at::Tensor>& col_w,
                                      const c10::List<at::Tensor>& col_b, bool color, bool save) {
  check_grid(x01, table, res, T);
  const int64_t N = x01.size(0);
  const Grid grid = make_grid(table, res, T);
  const int64_t LF = grid.L * grid.F;
  MLP dens(check_list(dens_w), check_list(dens_b));
  TORCH_CHECK(dens.in[0] == LF, "density MLP input must be L*F");
  const int G = dens.out.back();
  std::unique_ptr<MLP> col;
  if (color) {
    col = std::make_unique<MLP>(check_list(col_w), check_list(col_b));
    TORCH_CHECK(sh.dim() == 2 && sh.size(0) == N && sh.is_contiguous() && sh.scalar_type() == at::kFloat, "sh must be float32 [N, D]");
    TORCH_CHECK(col->in[0] == G + sh.size(1), "colour MLP input must be G + sh dims");
    TORCH_CHECK(col->out.back() == 3, "colour MLP must output 3 channels");
  }
  const int64_t SH = color ? sh.size(1) : 0;
  const auto opts = x01.options();
  at::Tensor sigma = at::empty({N}, opts);
  at::Tensor rgb = color ? at::empty({N, 3}, opts) : at::empty({0}, opts);
  std::vector<at::Tensor> saved;
  if (save) {
    for (size_t l = 0; l < dens.layers(); ++l) saved.push_back(at::empty({N, dens.in[l]}, opts));
    if (color)
      for (size_t l = 0; l < col->layers(); ++l) saved.push_back(at::empty({N, col->in[l]}, opts));
  }
  std::vector<float*> ptrs;
  for (auto& t : saved) ptrs.push_back(t.data_ptr<float>());
  field_forward_into(grid, dens, col.get(), x01.data_ptr<float>(), N, color ? sh.data_ptr<float>() : nullptr, SH,
                     sigma.data_ptr<float>(), color ? rgb.data_ptr<float>() : nullptr, ptrs);
  std::vector<at::Tensor> result{sigma, rgb};
  for (auto& t : saved) result.push_back(t);
  return result;
}

// The field after the density MLP's last hidden layer, for samples whose earlier
// activations are known (the early stop computed them): h [E, H] holds inputs of the
// last density layer, sample n's in row rows[n] (rows [N]; empty: row n, E = N).
// Returns [sigma [N], rgb [N, 3], colour-layer inputs...]: with the density activations
// they make the saved list of field_backward. The direction encoding is per ray:
// sh [R, D], sample n on ray ray[n].
std::vector<at::Tensor> head_forward(const at::Tensor& h, const at::Tensor& sh, const at::Tensor& ray,
                                     const at::Tensor& rows, const at::Tensor& w_last, const at::Tensor& b_last,
                                     const c10::List<at::Tensor>& col_w, const c10::List<at::Tensor>& col_b) {
  TORCH_CHECK(h.dim() == 2 && h.is_contiguous() && h.scalar_type() == at::kFloat, "h must be contiguous float32 [E, H]");
  const bool mapped = rows.numel() > 0 || h.size(0) != ray.numel();
  const int64_t N = mapped ? rows.numel() : h.size(0);
  const int64_t* rowp = mapped ? check_rows(rows, h.size(0)) : nullptr;
  TORCH_CHECK(ray.scalar_type() == at::kLong && ray.is_contiguous() && ray.numel() == N, "ray must be int64 [N]");
  const int64_t* rp_idx = ray.data_ptr<int64_t>();
  MLP last({w_last}, {b_last});
  MLP col(check_list(col_w), check_list(col_b));
  TORCH_CHECK(last.in[0] == h.size(1), "h does not match the last density layer");
  const int G = last.out[0], gcols = last.outp[0];
  TORCH_CHECK(sh.dim() == 2 && sh.is_contiguous() && sh.scalar_type() == at::kFloat, "sh must be float32 [R, D]");
  TORCH_CHECK(col.in[0] == G + sh.size(1) && col.out.back() == 3, "colour MLP must map G + sh dims to 3");
  for (int64_t n = 0; n < N; ++n) TORCH_CHECK(rp_idx[n] >= 0 && rp_idx[n] < sh.size(0), "ray index out of range");
  const int64_t SH = sh.size(1);
  const auto opts = h.options();
  at::Tensor sigma = at::empty({N}, opts), rgb = at::empty({N, 3}, opts);
  std::vector<at::Tensor> saved;
  for (size_t l = 0; l < col.layers(); ++l) saved.push_back(at::empty({N, col.in[l]}, opts));
  const int W = max_width(last, &col);
  const int64_t n_blocks = (N + kBlock - 1) / kBlock;
  const float *hp = h.data_ptr<float>(), *shp = sh.data_ptr<float>();
  float *sp = sigma.data_ptr<float>(), *rp = rgb.data_ptr<float>();
  const int64_t H = last.in[0];
  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> scratch(static_cast<size_t>(kBlock) * (W * 2 + H));
    float *gbuf = scratch.data(), *rawc = gbuf + static_cast<int64_t>(kBlock) * W, *hblk = rawc + static_cast<int64_t>(kBlock) * W;
    std::vector<float*> cin(col.layers());
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t n0 = blk * kBlock;
      const int B = static_cast<int>(std::min<int64_t>(kBlock, N - n0));
      for (size_t l = 0; l < col.layers(); ++l) cin[l] = saved[l].data_ptr<float>() + n0 * col.in[l];
      const float* hb = hp + n0 * H;
      if (mapped) {
        gather_rows(hp, H, rowp + n0, B, hblk);
        hb = hblk;
      }
      gemm_rows(hb, B, H, last.WT[0], gcols, gcols, last.bp[0], gbuf, gcols, false);
      for (int b = 0; b < B; ++b) sp[n0 + b] = std::exp(std::min(gbuf[b * gcols], kMaxLogSigma));
      const int CI = col.in[0], R = col.outp.back();
      for (int b = 0; b < B; ++b) {
        float* ci = cin[0] + static_cast<int64_t>(b) * CI;
        for (int k = 0; k < G; ++k) ci[k] = gbuf[b * gcols + k];
        const float* sr = shp + rp_idx[n0 + b] * SH;
        for (int k = 0; k < SH; ++k) ci[G + k] = sr[k];
      }
      mlp_fwd(col, B, cin, rawc, R, R);
      for (int b = 0; b < B; ++b)
        for (int k = 0; k < 3; ++k) rp[(n0 + b) * 3 + k] = 1.0f / (1.0f + std::exp(-rawc[b * R + k]));
    }
  });
  std::vector<at::Tensor> result{sigma, rgb};
  for (auto& t : saved) result.push_back(t);
  return result;
}

namespace {

// field_backward's inputs and outputs, checked; its three passes are the methods.
struct Backward {
  const Grid grid;
  const MLP dens;
  std::unique_ptr<MLP> col;  // null: density only
  std::vector<at::Tensor> saved;
  const int64_t* rowp;  // mapped: sample n's density inputs are row rowp[n] of saved[l]
  int64_t N, LF, dens_cols = 0;
  const float *xp, *gs, *gr, *sp, *rp;

  // Per-thread weight gradients acc[thread] (density layers, then colour) and the
  // encoding's gradient dep [L, N, F] (level-major: each level's scatter reads it contiguously).
  void mlps(std::vector<std::vector<float>>& acc, float* dep) const {
    const size_t nd = dens.layers(), nc = col ? col->layers() : 0;
    const int W = max_width(dens, col.get()), G = dens.out.back(), GL = col ? G : 1;
    const int64_t n_dens = dens.n_params, n_blocks = (N + kBlock - 1) / kBlock;
    at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
      float* g = acc[at::get_thread_num()].data();
      std::vector<float> scratch(static_cast<size_t>(kBlock) * W * 5 + static_cast<size_t>(kBlock) * LF +
                                 (rowp ? static_cast<size_t>(kBlock) * dens_cols : 0));
      float* gathered = scratch.data() + static_cast<int64_t>(kBlock) * (W * 5 + LF);  // mapped density inputs
      float* d_blk = scratch.data() + static_cast<int64_t>(5) * kBlock * W;  // B * LF
      float* mlp_scratch = scratch.data();                                  // 2 * B * W
      float* d_g = scratch.data() + static_cast<int64_t>(2) * kBlock * W;   // B * W
      float* d_ci = d_g + static_cast<int64_t>(kBlock) * W;                 // B * W
      float* d_raw = d_ci + static_cast<int64_t>(kBlock) * W;               // B * W
      std::vector<const float*> din(nd), cin(nc);
      for (int64_t blk = begin; blk < end; ++blk) {
        const int64_t n0 = blk * kBlock;
        const int B = static_cast<int>(std::min<int64_t>(kBlock, N - n0));
        for (size_t l = 0, off = 0; l < nd; off += static_cast<size_t>(kBlock) * dens.in[l], ++l) {
          if (rowp) {
            gather_rows(saved[l].data_ptr<float>(), dens.in[l], rowp + n0, B, gathered + off);
            din[l] = gathered + off;
          } else {
            din[l] = saved[l].data_ptr<float>() + n0 * dens.in[l];
          }
        }
        for (size_t l = 0; l < nc; ++l) cin[l] = saved[nd + l].data_ptr<float>() + n0 * col->in[l];
        // without colour only g[:, 0] (sigma) has a gradient: d_g is [B, 1]
        for (int64_t k = 0; k < static_cast<int64_t>(B) * GL; ++k) d_g[k] = 0.0f;
        if (col) {
          for (int b = 0; b < B; ++b)
            for (int k = 0; k < 3; ++k) {
              const float c = rp[(n0 + b) * 3 + k];
              d_raw[b * 3 + k] = gr[(n0 + b) * 3 + k] * c * (1.0f - c);
            }
          // only the gradient w.r.t. g is needed, not w.r.t. the direction encoding
          mlp_bwd(*col, B, cin, d_raw, g + n_dens, d_ci, G, mlp_scratch, W);
          for (int64_t k = 0; k < static_cast<int64_t>(B) * G; ++k) d_g[k] = d_ci[k];
        }
        for (int b = 0; b < B; ++b) {
          // sigma = exp(min(g0, 15)): its gradient is sigma below the clamp and 0 on it
          // (a gradient there cannot change sigma, and one loss then pushed g0 without end)
          if (sp[n0 + b] < kMaxSigma) d_g[b * GL] += gs[n0 + b] * sp[n0 + b];
        }
        mlp_bwd(dens, B, din, d_g, g, d_blk, static_cast<int>(LF), mlp_scratch, W, GL);
        for (int64_t l = 0; l < grid.L; ++l)
          for (int b = 0; b < B; ++b)
            for (int64_t f = 0; f < grid.F; ++f) dep[(l * N + n0 + b) * grid.F + f] = d_blk[b * LF + l * grid.F + f];
      }
    });
  }

  // Scatters dep into the table's gradient gt, one level per thread (levels interleaved
  // over the threads to balance cheap coarse and expensive fine levels): deterministic,
  // no atomics. Plain read-modify-writes: merging runs of samples in one cell cost more
  // than it saved.
  void scatter(const float* dep, float* gt, int n_threads) const {
    const int64_t F = grid.F;
#ifdef MVG_AVX2
    const bool vec = vector_levels(grid);
#else
    const bool vec = false;
#endif
    std::vector<float> xs_store;
    if (vec) {  // coordinates as [3, N + 8] for the 8-lane corner computation
      xs_store.assign(3 * (N + 8), 0.0f);
      for (int64_t n = 0; n < N; ++n)
        for (int k = 0; k < 3; ++k) xs_store[k * (N + 8) + n] = xp[n * 3 + k];
    }
    const int n_parts = static_cast<int>(std::min<int64_t>(n_threads, grid.L));
    at::parallel_for(0, n_parts, 1, [&](int64_t p0, int64_t p1) {
      for (int64_t part = p0; part < p1; ++part)
        for (int64_t l = part; l < grid.L; l += n_parts) {
          float* tab = gt + l * grid.T * F;
          const float* dl = dep + l * N * F;
#ifdef MVG_AVX2
          if (vec) {
            Corners8 cs;
            for (int64_t n0 = 0; n0 < N; n0 += 8) {
              const int n = static_cast<int>(std::min<int64_t>(8, N - n0));
              const float* xyz[3] = {xs_store.data() + n0, xs_store.data() + (N + 8) + n0,
                                     xs_store.data() + 2 * (N + 8) + n0};
              corners8(xyz, grid.res[l], grid.T, cs);
              for (int s = 0; s < n; ++s) {
                const float d0 = dl[(n0 + s) * 2], d1 = dl[(n0 + s) * 2 + 1];
                for (int c = 0; c < 8; ++c) {
                  float* t = tab + 2 * cs.idx[c][s];
                  t[0] += cs.w[c][s] * d0;
                  t[1] += cs.w[c][s] * d1;
                }
              }
            }
            continue;
          }
#endif
          for (int64_t n = 0; n < N; ++n) {
            int64_t idx[8];
            float w[8];
            corners(xp + n * 3, grid.res[l], grid.T, idx, w);
            const float* d = dl + n * F;
            for (int c = 0; c < 8; ++c)
              for (int64_t f = 0; f < F; ++f) tab[idx[c] * F + f] += w[c] * d[f];
          }
        }
    });
  }

  // The per-thread weight gradients reduced in thread order (deterministic), as
  // (W, b) tensors per layer, density layers then colour.
  std::vector<at::Tensor> weight_grads(const std::vector<std::vector<float>>& acc, const at::TensorOptions& opts) const {
    std::vector<float> total(acc[0].size(), 0.0f);
    for (const auto& a : acc)
      for (size_t k = 0; k < total.size(); ++k) total[k] += a[k];
    std::vector<at::Tensor> result;
    int64_t off = 0;
    auto emit = [&](const MLP& m) {
      for (size_t l = 0; l < m.layers(); ++l) {
        const int64_t nw = static_cast<int64_t>(m.out[l]) * m.in[l];
        at::Tensor gw = at::empty({m.out[l], m.in[l]}, opts);
        std::copy(total.begin() + off, total.begin() + off + nw, gw.data_ptr<float>());
        off += nw;
        at::Tensor gb = at::empty({m.out[l]}, opts);
        std::copy(total.begin() + off, total.begin() + off + m.out[l], gb.data_ptr<float>());
        off += m.out[l];
        result.push_back(gw);
        result.push_back(gb);
      }
    };
    emit(dens);
    if (col) emit(*col);
    return result;
  }
};

}  // namespace

// Returns [grad_table [L*T, F], grads of density layers (W, b)..., grads of colour layers (W, b)...].
// With rows [N] (not empty) sample n's density-layer inputs are in row rows[n] of
// saved[l] (a march's store); the colour-layer inputs are always row n.
std::vector<at::Tensor> field_backward(const at::Tensor& x01, const at::Tensor& grad_sigma, const at::Tensor& grad_rgb,
                                       const at::Tensor& sigma, const at::Tensor& rgb,
                                       const c10::List<at::Tensor>& saved_list, const at::Tensor& rows,
                                       const at::Tensor& table,
                                       const at::Tensor& res, int64_t T, const c10::List<at::Tensor>& dens_w,
                                       const c10::List<at::Tensor>& dens_b, const c10::List<at::Tensor>& col_w,
                                       const c10::List<at::Tensor>& col_b, bool color) {
  check_grid(x01, table, res, T);
  const int64_t N = x01.size(0);
  Backward bw{make_grid(table, res, T), MLP(check_list(dens_w), check_list(dens_b)),
              color ? std::make_unique<MLP>(check_list(col_w), check_list(col_b)) : nullptr,
              check_list(saved_list), nullptr, N, 0};
  bw.LF = bw.grid.L * bw.grid.F;
  const size_t nd = bw.dens.layers(), nc = color ? bw.col->layers() : 0;
  TORCH_CHECK(bw.saved.size() == nd + nc, "saved activations do not match the MLPs");
  const bool mapped = rows.numel() > 0;
  if (mapped) TORCH_CHECK(rows.numel() == N, "rows must be [N]");
  bw.rowp = mapped ? check_rows(rows, bw.saved[0].size(0)) : nullptr;
  for (size_t l = 0; l < nd; ++l) {
    const at::Tensor& s = bw.saved[l];
    TORCH_CHECK(s.is_contiguous() && s.size(0) == bw.saved[0].size(0) && s.size(1) == bw.dens.in[l] && (mapped || s.size(0) == N), "saved density inputs do not match");
    bw.dens_cols += bw.dens.in[l];
  }
  TORCH_CHECK(grad_sigma.is_contiguous() && grad_sigma.numel() == N, "grad_sigma must be [N]");
  if (color) TORCH_CHECK(grad_rgb.is_contiguous() && grad_rgb.numel() == 3 * N, "grad_rgb must be [N, 3]");
  bw.xp = x01.data_ptr<float>();
  bw.gs = grad_sigma.data_ptr<float>();
  bw.gr = color ? grad_rgb.data_ptr<float>() : nullptr;
  bw.sp = sigma.data_ptr<float>();
  bw.rp = color ? rgb.data_ptr<float>() : nullptr;
  const int n_threads = at::get_num_threads();
  std::vector<std::vector<float>> acc(n_threads, std::vector<float>(bw.dens.n_params + (color ? bw.col->n_params : 0), 0.0f));
  at::Tensor d_enc = at::empty({bw.grid.L, N, bw.grid.F}, x01.options());
  bw.mlps(acc, d_enc.data_ptr<float>());
  at::Tensor grad_table = at::zeros(table.sizes(), table.options());
  bw.scatter(d_enc.data_ptr<float>(), grad_table.data_ptr<float>(), n_threads);
  std::vector<at::Tensor> result{grad_table};
  for (auto& g : bw.weight_grads(acc, x01.options())) result.push_back(g);
  return result;
}

at::Tensor hash_encode(const at::Tensor& x01, const at::Tensor& table, const at::Tensor& res, int64_t T) {
  check_grid(x01, table, res, T);
  const int64_t N = x01.size(0);
  const Grid grid = make_grid(table, res, T);
  at::Tensor out = at::empty({N, grid.L * grid.F}, x01.options());
  const float* xp = x01.data_ptr<float>();
  float* op = out.data_ptr<float>();
  at::parallel_for(0, N, 1024, [&](int64_t b, int64_t e) {
    for (int64_t n = b; n < e; n += kBlock)
      encode_block(grid, xp + n * 3, static_cast<int>(std::min<int64_t>(kBlock, e - n)), op + n * grid.L * grid.F, grid.L * grid.F);
  });
  return out;
}

}  // namespace mvgnerf_nerf
