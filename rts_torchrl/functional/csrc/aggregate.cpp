// The elite aggregation of EliteAggregator.aggregate (App. C) in one call: the temperature
// softmax over the kept candidates, the weighted sum of the euclidean dimensions, the
// weighted Karcher mean of every rotation block (rts_so3_karcher_mean_f32 of so3.cpp, all
// blocks and steps of a batch in one iteration, as the torch path batches them) and the
// gripper rule (continuous: clipped weighted mean; discrete: weighted vote with the
// nearest-candidate fallback), in float. Each torch op of that path is one pass over ten
// candidates (5-10 us of dispatch, ~60 ops per decision); here it is a few loops.
// Sums run over the candidates in order and exp comes from the C library, so values agree
// with the torch path to float rounding, not bit for bit. Compiled into the same library as
// dtw.cpp and so3.cpp.
#include <cmath>
#include <cstdint>
#include <limits>
#include <new>
#include <vector>

extern "C" int64_t rts_so3_karcher_mean_f32(const float* rotvecs, const float* weights,
                                            int64_t n, int64_t k, float tol, int64_t max_iter,
                                            float* out);

extern "C" {

// actions [b, k, h, a] and sims [b, k] float32, mask [b, k] (0/1 bytes); the column lists
// euclid [e], rotations [r] (first column of each 3-D block) and grippers [g] partition the
// a columns (the caller checks). gripper_mode 0 = continuous, 1 = discrete; low / high clip
// the continuous mean where has_low / has_high. Writes prior [b, h, a] (zero where no
// candidate is kept) and weights [b, k]. Returns 0; 1 for a NaN/Inf action, 2 for a NaN/Inf
// similarity of a kept candidate (nothing written then: the caller's checks raise), -1 if
// a work buffer could not be allocated (no C++ exception crosses the C ABI).
int64_t rts_elite_aggregate_f32(const float* actions, const float* sims, const uint8_t* mask,
                                int64_t b, int64_t k, int64_t h, int64_t a, float tau,
                                const int64_t* euclid, int64_t e, const int64_t* rotations,
                                int64_t r, const int64_t* grippers, int64_t g,
                                int64_t gripper_mode, float contested, int64_t has_low,
                                float low, int64_t has_high, float high, float tol,
                                int64_t max_iter, float* prior, float* weights) {
  const int64_t total = b * k * h * a;
  for (int64_t i = 0; i < total; ++i) {
    if (!std::isfinite(actions[i])) return 1;
  }
  for (int64_t i = 0; i < b * k; ++i) {
    if (mask[i] && !std::isfinite(sims[i])) return 2;
  }
  const float lowest = std::numeric_limits<float>::lowest();  // torch.finfo(float32).min
  const float tiny = std::numeric_limits<float>::min();       // torch.finfo(float32).tiny
  const float neg_inf = -std::numeric_limits<float>::infinity();
  std::vector<float> rot_in, rot_w, rot_out;
  std::vector<uint8_t> kept_rows;
  try {
    kept_rows.resize(static_cast<size_t>(b));
    rot_in.resize(static_cast<size_t>(b * r * h * k * 3));
    rot_w.resize(static_cast<size_t>(b * r * h * k));
    rot_out.resize(static_cast<size_t>(b * r * h * 3));
  } catch (const std::bad_alloc&) {
    return -1;
  }
  for (int64_t bi = 0; bi < b; ++bi) {
    const float* s = sims + bi * k;
    const uint8_t* m = mask + bi * k;
    const float* act = actions + bi * k * h * a;
    float* w = weights + bi * k;
    float* out = prior + bi * h * a;
    // softmax_weights: masked max, (s - max) / tau, exp, normalised by the clamped sum
    float top = lowest;
    bool kept = false;
    for (int64_t j = 0; j < k; ++j) {
      const float v = m[j] ? s[j] : lowest;
      if (v > top) top = v;
      kept = kept || m[j];
    }
    kept_rows[bi] = kept;
    float sum = 0.0f;
    for (int64_t j = 0; j < k; ++j) {
      w[j] = m[j] ? std::exp((s[j] - top) / tau) : 0.0f;
      sum += w[j];
    }
    const float denom = std::fmax(sum, tiny);
    for (int64_t j = 0; j < k; ++j) w[j] /= denom;
    for (int64_t i = 0; i < h * a; ++i) out[i] = 0.0f;
    // rotation blocks: gathered as [b, r, h, k, 3] for one joint Karcher iteration below,
    // rows without a kept candidate too (zero weights), as the torch path batches them: a
    // NaN update there keeps every mean iterating, as it does in torch
    for (int64_t ri = 0; ri < r; ++ri) {
      for (int64_t t = 0; t < h; ++t) {
        const int64_t mean = (bi * r + ri) * h + t;
        for (int64_t j = 0; j < k; ++j) {
          const float* v = act + (j * h + t) * a + rotations[ri];
          float* dst = rot_in.data() + (mean * k + j) * 3;
          dst[0] = v[0];
          dst[1] = v[1];
          dst[2] = v[2];
          rot_w[mean * k + j] = w[j];
        }
      }
    }
    if (!kept) continue;  // the prior stays zero
    // euclidean dimensions: sum_k w_k a_k
    for (int64_t t = 0; t < h; ++t) {
      for (int64_t c = 0; c < e; ++c) {
        const int64_t col = euclid[c];
        float acc = 0.0f;
        for (int64_t j = 0; j < k; ++j) acc += w[j] * act[(j * h + t) * a + col];
        out[t * a + col] = acc;
      }
    }
    // grippers
    for (int64_t gi = 0; gi < g; ++gi) {
      const int64_t col = grippers[gi];
      for (int64_t t = 0; t < h; ++t) {
        float value;
        if (gripper_mode == 0) {
          float wsum = 0.0f, acc = 0.0f;
          for (int64_t j = 0; j < k; ++j) {
            wsum += w[j];
            acc += w[j] * act[(j * h + t) * a + col];
          }
          value = acc / std::fmax(wsum, tiny);
          if (has_low) value = std::fmax(value, low);
          if (has_high) value = std::fmin(value, high);
        } else {
          // share of each active candidate's command; the largest share (first of ties)
          // wins if it reaches `contested`, else the most similar kept candidate's command
          float wsum = 0.0f;
          for (int64_t j = 0; j < k; ++j) wsum += w[j];
          const float norm = std::fmax(wsum, tiny);
          float best_share = -1.0f;
          int64_t winner = 0, nearest = 0;
          float nearest_sim = neg_inf;
          for (int64_t i = 0; i < k; ++i) {
            const float ci = act[(i * h + t) * a + col];
            float share = -1.0f;
            if (w[i] > 0.0f) {
              float acc = 0.0f;
              for (int64_t j = 0; j < k; ++j) {
                if (w[j] > 0.0f && act[(j * h + t) * a + col] == ci) acc += w[j];
              }
              share = acc / norm;
              // w > 0 only for kept candidates, whose similarities are finite
              if (s[i] > nearest_sim) {
                nearest_sim = s[i];
                nearest = i;
              }
            }
            if (share > best_share) {
              best_share = share;
              winner = i;
            }
          }
          const int64_t pick = best_share >= contested ? winner : nearest;
          value = act[(pick * h + t) * a + col];
        }
        out[t * a + col] = value;
      }
    }
  }
  if (r > 0) {
    // rows without a kept candidate have zero weights: their prior stays zero (the means
    // are not copied there)
    if (rts_so3_karcher_mean_f32(rot_in.data(), rot_w.data(), b * r * h, k, tol, max_iter,
                                 rot_out.data()) < 0) {
      return -1;
    }
    for (int64_t bi = 0; bi < b; ++bi) {
      if (!kept_rows[bi]) continue;
      for (int64_t ri = 0; ri < r; ++ri) {
        for (int64_t t = 0; t < h; ++t) {
          const float* v = rot_out.data() + ((bi * r + ri) * h + t) * 3;
          float* dst = prior + (bi * h + t) * a + rotations[ri];
          dst[0] = v[0];
          dst[1] = v[1];
          dst[2] = v[2];
        }
      }
    }
  }
  return 0;
}

}  // extern "C"
