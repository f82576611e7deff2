// The fast sampler's march (nerf/ops/march.py): occupancy, intervals and early stop in
// one pass, on the candidates t [R, S] of each ray's [near, far]. A candidate is occupied
// when its cell of the resolution^3 grid `binary` is and far > near. Intervals as
// sample_intervals: [start_i, end_i] between the midpoints of neighbouring samples,
// clamped to [near, far]; delta_i = (end_i - start_i) |d|.
// The density runs front to back in rounds of `width` occupied samples over the rays
// whose transmittance is still above eps. Kept: evaluated and
// T_i = exp(-sum_{j<i} sigma_j delta_j) > eps. Occupancy is only tested up to each ray's
// last round, so candidates behind opaque surfaces cost nothing. The density comes from
// a DensityField; with save, the march keeps what it returns to save for every
// evaluated sample (the field's activations), so the kept samples need not repeat it:
// save 2 every layer's input (training's backward), 1 the last layer's only (what
// head_forward reads, at a fraction of the memory traffic: rendering), 0 nothing.
// Mirrors ops/march.py's march_torch (tested against it).
#include "occupancy.h"
#include "ops.h"

namespace mvgnerf_nerf {
namespace {

struct March {
  // inputs
  int64_t R, S, r, w;
  const float *op, *dp, *tp, *np, *fp, *nrm, *ab;
  const bool* bp;
  float ext[3], rf, log_eps;
  const DensityField& density;
  int64_t save;
  at::TensorOptions opts;
  // per candidate: sigma, dl and the locations are only read where evaluated (uninitialised)
  std::unique_ptr<float[]> sigma, dl;
  std::unique_ptr<int32_t[]> loc_round, loc_row;  // where each evaluated sample's point is: (round, row)
  std::vector<uint8_t> evaluated, active;
  std::vector<float> optical;
  std::vector<int64_t> next, count, offset, buf, where;
  // per round: the points x01 [M, 3], in the box [M], first row in the store
  std::vector<at::Tensor> round_x01, round_inside;
  std::vector<int64_t> round_base;
  // with save, every round's saved activations go to one store per entry, grown as
  // needed: the kept samples then point at their rows instead of being copied out
  // (save 1: the earlier entries stay undefined and the field uses scratch for them)
  std::vector<int64_t> widths;
  std::vector<at::Tensor> store;
  int64_t used = 0, cap = 0;

  bool saved(size_t layer) const { return save == 2 || (save == 1 && layer + 1 == widths.size()); }

  bool occupied(int64_t ray, int64_t i) const {
    return fp[ray] > np[ray] && cell_occupied(op + ray * 3, dp + ray * 3, tp[ray * S + i], ab, ext, rf, r, bp);
  }

  float delta(int64_t ray, int64_t i) const {
    const float* tr = tp + ray * S;
    const float lo = np[ray], hi = fp[ray];
    float a = i == 0 ? lo : 0.5f * (tr[i] + tr[i - 1]);
    float b = i == S - 1 ? hi : 0.5f * (tr[i + 1] + tr[i]);
    a = std::min(std::max(a, lo), hi);
    b = std::min(std::max(b, lo), hi);
    return (b - a) * nrm[ray];
  }

  void reserve(int64_t need) {
    if (need <= cap) return;
    const int64_t grown = std::max({need, 2 * cap, R * std::min(w, S) * 2});
    for (size_t l = 0; l < store.size(); ++l) {
      if (!saved(l)) continue;
      at::Tensor bigger = at::empty({grown, widths[l]}, opts);
      if (used > 0) bigger.narrow(0, 0, used).copy_(store[l].narrow(0, 0, used));
      store[l] = bigger;
    }
    cap = grown;
  }

  // This round's occupied candidates of each active ray, in order, into buf; the
  // offsets of each ray's; returns their number.
  int64_t select_round() {
    buf.resize(static_cast<size_t>(R * w));
    at::parallel_for(0, R, 16, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray) {
        count[ray] = 0;
        if (!active[ray]) continue;
        int64_t i = next[ray], taken = 0;
#ifdef MVG_AVX2
        if (fp[ray] > np[ray] && r <= 1024)
          while (i + 8 <= S && taken < w) {  // eight candidates at a time
            uint32_t bits = occupied8(op + ray * 3, dp + ray * 3, tp + ray * S + i, ab, ext, rf, static_cast<int32_t>(r), bp);
            int j = 0;
            for (; j < 8 && taken < w; ++j)
              if ((bits >> j) & 1) buf[ray * w + taken++] = ray * S + i + j;
            i += j;
          }
#endif
        for (; i < S && taken < w; ++i)
          if (occupied(ray, i)) buf[ray * w + taken++] = ray * S + i;
        next[ray] = i;
        count[ray] = taken;
        if (i >= S) active[ray] = 0;  // nothing left after this round
      }
    });
    offset[0] = 0;
    for (int64_t ray = 0; ray < R; ++ray) offset[ray + 1] = offset[ray] + count[ray];
    return offset[R];
  }

  // The M selected samples' points and intervals, their densities, and each ray's
  // optical depth so far (a ray stops once its transmittance is below eps).
  void evaluate_round(int64_t M) {
    where.resize(M);
    const int32_t round = static_cast<int32_t>(round_x01.size());
    at::Tensor x01 = at::empty({M, 3}, opts);
    at::Tensor inside_t = at::empty({M}, opts.dtype(at::kBool));
    bool* inside = inside_t.data_ptr<bool>();
    float* xp = x01.data_ptr<float>();
    at::parallel_for(0, R, 16, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray)
        for (int64_t j = 0; j < count[ray]; ++j) {
          const int64_t m = offset[ray] + j, k = buf[ray * w + j];
          where[m] = k;
          loc_round[k] = round;
          loc_row[k] = static_cast<int32_t>(m);
          float x[3];
          ray_point(op + ray * 3, dp + ray * 3, tp[k], x);
          bool in = true;
          for (int c = 0; c < 3; ++c) {
            in &= (x[c] >= ab[c]) & (x[c] <= ab[3 + c]);
            xp[m * 3 + c] = std::clamp((x[c] - ab[c]) / ext[c], 0.0f, 1.0f);
          }
          inside[m] = in;
          dl[k] = delta(ray, k - ray * S);
        }
    });
    at::Tensor sigma_r = at::empty({M}, opts);
    std::vector<float*> ptrs;
    if (save) {
      reserve(used + M);
      for (size_t l = 0; l < store.size(); ++l)
        ptrs.push_back(saved(l) ? store[l].data_ptr<float>() + used * widths[l] : nullptr);
    }
    density.evaluate(xp, M, sigma_r.data_ptr<float>(), ptrs);
    const float* sp = sigma_r.data_ptr<float>();
    at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray) {
        for (int64_t m = offset[ray]; m < offset[ray + 1]; ++m) {
          const int64_t k = where[m];
          sigma[k] = inside[m] ? sp[m] : 0.0f;
          evaluated[k] = 1;
          optical[ray] += sigma[k] * dl[k];
        }
        if (active[ray] && !(optical[ray] < log_eps)) active[ray] = 0;
      }
    });
    round_x01.push_back(x01);
    round_inside.push_back(inside_t);
    round_base.push_back(used);
    if (save) used += M;
  }

  // Marks the kept samples (evaluated, transmittance above eps) and counts them per ray.
  int64_t keep() {
    at::parallel_for(0, R, 64, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray) {
        float acc = 0.0f;  // sum_{j<i} sigma_j delta_j; exp(-acc) > eps in log space
        int64_t c = 0;
        for (int64_t i = 0; i < next[ray]; ++i) {  // the evaluated samples all lie before next
          const int64_t k = ray * S + i;
          if (!evaluated[k]) continue;
          const bool kept = acc < log_eps;
          evaluated[k] = kept;
          c += kept;
          acc += sigma[k] * dl[k];
        }
        count[ray] = c;
      }
    });
    offset[0] = 0;
    for (int64_t ray = 0; ray < R; ++ray) offset[ray + 1] = offset[ray] + count[ray];
    return offset[R];
  }

  // [idx [N], delta [N], x01 [N, 3], inside [N], rows [N] (save) or [0], stores...].
  std::vector<at::Tensor> gather(int64_t N) {
    at::Tensor idx = at::empty({N}, opts.dtype(at::kLong)), dk = at::empty({N}, opts);
    at::Tensor x01 = at::empty({N, 3}, opts), inside = at::empty({N}, opts.dtype(at::kBool));
    at::Tensor rows = at::empty({save ? N : 0}, opts.dtype(at::kLong));
    int64_t* ip = idx.data_ptr<int64_t>();
    int64_t* rw = rows.data_ptr<int64_t>();
    float *dkp = dk.data_ptr<float>(), *xo = x01.data_ptr<float>();
    bool* io = inside.data_ptr<bool>();
    at::parallel_for(0, R, 16, [&](int64_t b, int64_t e) {
      for (int64_t ray = b; ray < e; ++ray) {
        int64_t n = offset[ray];
        for (int64_t i = 0; i < next[ray]; ++i) {
          const int64_t k = ray * S + i;
          if (!evaluated[k]) continue;
          const int32_t rd = loc_round[k];
          const int64_t row = loc_row[k];
          ip[n] = k;
          dkp[n] = dl[k];
          const float* xs = round_x01[rd].data_ptr<float>() + row * 3;
          for (int c = 0; c < 3; ++c) xo[n * 3 + c] = xs[c];
          io[n] = round_inside[rd].data_ptr<bool>()[row];
          if (save) rw[n] = round_base[rd] + row;
          ++n;
        }
      }
    });
    std::vector<at::Tensor> result{idx, dk, x01, inside, rows};
    // a store is undefined when no round evaluated anything (every ray missed or crossed only empty cells)
    for (size_t l = 0; l < store.size(); ++l)
      result.push_back(saved(l) && store[l].defined() ? store[l].narrow(0, 0, used) : at::empty({0, widths[l]}, opts));
    return result;
  }
};

}  // namespace

// Returns the kept samples in flat [R, S] order: [idx [N] int64, delta [N], x01 [N, 3],
// inside [N] bool, rows [N] int64 (with save; else empty), and with save one store per
// entry of density->saved_widths() [E, width]... (save 1: all but the last [0, width]):
// kept sample n's in row rows[n].
std::vector<at::Tensor> march(const at::Tensor& origins, const at::Tensor& dirs, const at::Tensor& t,
                              const at::Tensor& near, const at::Tensor& far, const at::Tensor& dnorm,
                              const at::Tensor& binary, const at::Tensor& aabb,
                              const c10::intrusive_ptr<DensityField>& density, double eps, int64_t width, int64_t save) {
  check_rays(origins, dirs, t, aabb);
  const int64_t R = t.size(0), S = t.size(1);
  for (const at::Tensor* a : {&near, &far, &dnorm})
    TORCH_CHECK(a->is_contiguous() && a->scalar_type() == at::kFloat && a->numel() == R, "near, far, dnorm must be float32 [R]");
  TORCH_CHECK(binary.scalar_type() == at::kBool && binary.is_contiguous(), "binary must be a contiguous bool grid");
  TORCH_CHECK(width > 0, "round width must be positive");
  TORCH_CHECK(save >= 0 && save <= 2, "save must be 0 (nothing), 1 (the last layer's input) or 2 (every layer's)");
  const int64_t ncell = binary.numel();
  const int64_t r = std::llround(std::cbrt(static_cast<double>(ncell)));
  TORCH_CHECK(r * r * r == ncell, "binary must hold resolution^3 cells");
  const float* ab = aabb.data_ptr<float>();
  March m{R, S, r, std::min(width, S), origins.data_ptr<float>(), dirs.data_ptr<float>(), t.data_ptr<float>(),
          near.data_ptr<float>(), far.data_ptr<float>(), dnorm.data_ptr<float>(), ab, binary.data_ptr<bool>(),
          {ab[3] - ab[0], ab[4] - ab[1], ab[5] - ab[2]}, static_cast<float>(r),
          eps > 0 ? -std::log(static_cast<float>(eps)) : INFINITY, *density, save, t.options()};
  m.sigma.reset(new float[R * S]);
  m.dl.reset(new float[R * S]);
  m.loc_round.reset(new int32_t[R * S]);
  m.loc_row.reset(new int32_t[R * S]);
  m.evaluated.assign(static_cast<size_t>(R * S), 0);
  m.active.assign(R, 1);
  m.optical.assign(R, 0.0f);
  m.next.assign(R, 0);
  m.count.resize(R);
  m.offset.resize(R + 1);
  if (save) {
    m.widths = density->saved_widths();
    m.store.resize(m.widths.size());
  }
  for (int64_t M; (M = m.select_round()) > 0;) m.evaluate_round(M);
  return m.gather(m.keep());
}

}  // namespace mvgnerf_nerf
