// What RetrieveThenSteerPolicy._steer does after retrieval for one decision whose stages are
// the shipped ones, in one call: the DTW consistency filter (consistency_filter_f32 of
// dtw.cpp), the guidance (AdaptiveGuidance's schedule, with EvidenceGuidance's source-episode
// and spread strengths), the agreement gate's step rule and the elite aggregation
// (rts_elite_aggregate_f32 of aggregate.cpp). Each torch op of those stages is one pass over
// ten candidates (5-10 us of dispatch, ~150 ops and ~60 tensordict reads and writes per
// decision); here it is a few loops. The filter and the aggregation are the same code the
// stages call; the guidance sums in candidate order in float (the spread in double) and its
// sigmoid uses the C library's exp, so t0 agrees with the stages' torch path to float
// rounding, not bit for bit. Compiled into the same library as dtw.cpp.
#include <cmath>
#include <cstdint>
#include <new>
#include <vector>

#if defined(__clang__)
#pragma clang fp contract(off)  // clang ignores the optimize attribute below
#endif

extern "C" void rts_dtw_consistency_filter_f32(const float* chunks, const uint8_t* mask,
                                               int64_t batch, int64_t k, int64_t rows,
                                               int64_t dims, float kappa, float* r_out,
                                               uint8_t* keep_out);
extern "C" int64_t rts_elite_aggregate_f32(
    const float* actions, const float* sims, const uint8_t* mask, int64_t b, int64_t k,
    int64_t h, int64_t a, float tau, const int64_t* euclid, int64_t e, const int64_t* rotations,
    int64_t r, const int64_t* grippers, int64_t g, int64_t gripper_mode, float contested,
    int64_t has_low, float low, int64_t has_high, float high, float tol, int64_t max_iter,
    float* prior, float* weights);

namespace {

bool all_finite(const float* x, int64_t n) {
  for (int64_t i = 0; i < n; ++i)
    if (!std::isfinite(x[i])) return false;
  return true;
}

float clampf(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }

// candidate_spread (functional/evidence.py) of one decision: RMS spread of the kept windows
// around their mean, 0 with fewer than two kept; double accumulators.
float spread_of(const float* x, const uint8_t* keep, int64_t k, int64_t ha) {
  int64_t n = 0;
  for (int64_t j = 0; j < k; ++j) n += keep[j] ? 1 : 0;
  if (n < 2) return 0.0f;
  std::vector<double> mean(static_cast<size_t>(ha), 0.0);
  for (int64_t j = 0; j < k; ++j) {
    if (!keep[j]) continue;
    const float* xj = x + j * ha;
    for (int64_t i = 0; i < ha; ++i) mean[i] += xj[i];
  }
  for (int64_t i = 0; i < ha; ++i) mean[i] /= static_cast<double>(n);
  double total = 0.0;
  for (int64_t j = 0; j < k; ++j) {
    if (!keep[j]) continue;
    const float* xj = x + j * ha;
    double sq = 0.0;
    for (int64_t i = 0; i < ha; ++i) {
      const double d = xj[i] - mean[i];
      sq += d * d;
    }
    total += sq / static_cast<double>(ha);
  }
  return static_cast<float>(std::sqrt(total / static_cast<double>(n)));
}

}  // namespace

extern "C" {

// No contraction into fused multiply-adds: t0 * N - 1e-6 rounds twice, as in numpy/torch.
// One decision's candidates after retrieval, K = k windows of h x a:
//   actions [k, h, a] (environment space, aggregated), dtw_actions [k, h, a] (the DTW
//   filter's space), spread_actions [k, h, a] (the evidence spread's space), sims [k],
//   mask [k] (0/1, the candidates kept so far), episodes [k] with counted [k] (0/1: a valid
//   memory row, its episode counts);
//   p (double): s_ref, s_scale, c_max, alpha, beta, gamma, t_min, fixed_t0 (NaN: none),
//   kappa, spread_low, spread_high, tau, contested, gripper low (NaN: none), gripper high
//   (NaN: none), Karcher tol;
//   f (int64): use_dtw, evidence, min_episodes, full_episodes, num_steps (0: no step rule),
//   gripper_mode (0 continuous, 1 discrete), Karcher max_iter;
//   columns of the action layout as for rts_elite_aggregate_f32.
// Writes keep [k] (0/1), dtw_r [k] (with use_dtw), weights [k], prior [h, a] (zero without
// a kept prior), out_f [3] = confidence, t0, evidence, out_u8 [1] = has_prior.
// Returns the distinct source episodes of the kept candidates (>= 0); -2 for a NaN/Inf
// action, or similarity of a kept candidate (nothing is written: the stages' own checks
// raise), -1 if a work buffer could not be allocated.
__attribute__((optimize("fp-contract=off")))
int64_t rts_steer_one_f32(const float* actions, const float* dtw_actions,
                          const float* spread_actions, const float* sims, const uint8_t* mask,
                          const int64_t* episodes, const uint8_t* counted, int64_t k, int64_t h,
                          int64_t a, const double* p, const int64_t* f, const int64_t* euclid,
                          int64_t e, const int64_t* rotations, int64_t r,
                          const int64_t* grippers, int64_t g, uint8_t* keep, float* dtw_r,
                          float* weights, float* prior, float* out_f, uint8_t* out_u8) {
  const int64_t ha = h * a;
  const bool use_dtw = f[0] != 0, evidence = f[1] != 0;
  if (!all_finite(actions, k * ha) || !all_finite(dtw_actions, k * ha)
      || !all_finite(spread_actions, k * ha))
    return -2;
  for (int64_t j = 0; j < k; ++j)
    if (mask[j] && !std::isfinite(sims[j])) return -2;
  try {
    // the DTW consistency filter (the stage's one-call kernel)
    if (use_dtw) {
      rts_dtw_consistency_filter_f32(dtw_actions, mask, 1, k, h, a, static_cast<float>(p[8]),
                                     dtw_r, keep);
    } else {
      for (int64_t j = 0; j < k; ++j) keep[j] = mask[j];
    }
    // the guidance: AdaptiveGuidance's mean similarity and DTW spread of the kept candidates
    bool has = false;
    float count = 0.0f, sim_sum = 0.0f, r_sum = 0.0f;
    for (int64_t j = 0; j < k; ++j) {
      if (!keep[j]) continue;
      has = true;
      count += 1.0f;
      sim_sum += sims[j];
      if (use_dtw) r_sum += dtw_r[j];
    }
    const float denom = count < 1.0f ? 1.0f : count;
    const float mean_sim = sim_sum / denom;
    float sigma = 0.0f;
    if (use_dtw) {
      const float mean_r = r_sum / denom;
      float var = 0.0f;
      for (int64_t j = 0; j < k; ++j) {
        if (!keep[j]) continue;
        const float d = dtw_r[j] - mean_r;
        var += d * d;
      }
      sigma = std::sqrt(var / denom);
    }
    const float c_max = static_cast<float>(p[2]);
    const float s_tilde =
        clampf((mean_sim - static_cast<float>(p[0])) / static_cast<float>(p[1]), -c_max, c_max);
    const float confidence =
        static_cast<float>(p[3]) * s_tilde - static_cast<float>(p[4]) * sigma;
    float t0;
    if (std::isnan(p[7])) {
      const float z = -static_cast<float>(p[5]) * confidence;
      const float sig = 1.0f / (1.0f + std::exp(-z));
      t0 = static_cast<float>(p[6]) + static_cast<float>(1.0 - p[6]) * sig;
    } else {
      t0 = static_cast<float>(p[7]);
    }
    if (!has) t0 = 1.0f;
    out_f[0] = has ? confidence : 0.0f;
    // EvidenceGuidance: distinct source episodes and the spread of the kept windows
    int64_t n = 0;
    float strength = 0.0f;
    if (evidence) {
      std::vector<int64_t> seen;
      for (int64_t j = 0; j < k; ++j) {
        if (!keep[j] || !counted[j]) continue;
        bool fresh = true;
        for (int64_t s : seen) fresh = fresh && s != episodes[j];
        if (fresh) seen.push_back(episodes[j]);
      }
      n = static_cast<int64_t>(seen.size());
      const float lam_n = clampf(
          (static_cast<float>(n) - static_cast<float>(f[2]) + 1.0f)
              / static_cast<float>(f[3] - f[2] + 1),
          0.0f, 1.0f);
      // the spread of the kept candidates with a valid memory row, as the episode count
      std::vector<uint8_t> valid(static_cast<size_t>(k));
      for (int64_t j = 0; j < k; ++j) valid[j] = keep[j] && counted[j];
      const float spread = spread_of(spread_actions, valid.data(), k, ha);
      const float lam_d = clampf((static_cast<float>(p[10]) - spread)
                                     / static_cast<float>(p[10] - p[9]),
                                 0.0f, 1.0f);
      strength = lam_n * lam_d;
      has = has && strength > 0.0f;
      t0 = has ? 1.0f - strength * (1.0f - t0) : 1.0f;
    }
    out_f[2] = has ? strength : 0.0f;
    // the agreement gate's step rule: ceil(t0 N - 1e-6) < N in float
    if (has && f[4] > 0) {
      const float steps = static_cast<float>(f[4]);
      has = std::ceil(t0 * steps - 1e-6f) < steps;
    }
    if (!has) t0 = 1.0f;
    out_f[1] = t0;
    out_u8[0] = has ? 1 : 0;
    for (int64_t j = 0; j < k; ++j) weights[j] = 0.0f;
    for (int64_t i = 0; i < ha; ++i) prior[i] = 0.0f;
    if (has) {
      const bool has_low = !std::isnan(p[13]), has_high = !std::isnan(p[14]);
      const int64_t code = rts_elite_aggregate_f32(
          actions, sims, keep, 1, k, h, a, static_cast<float>(p[11]), euclid, e, rotations, r,
          grippers, g, f[5], static_cast<float>(p[12]), has_low,
          has_low ? static_cast<float>(p[13]) : 0.0f, has_high,
          has_high ? static_cast<float>(p[14]) : 0.0f, static_cast<float>(p[15]), f[6], prior,
          weights);
      if (code < 0) return -1;
    }
    return n;
  } catch (const std::bad_alloc&) {
    return -1;
  }
}

}  // extern "C"
