// Weighted geodesic (Karcher) mean of rotations on unit quaternions, in one call.
//
// The same fixed-point iteration as rts_torchrl.functional.so3._karcher_mean_torch, step for
// step and in float like its float32 torch path: started at each mean's heaviest rotation
// (the first of equal weights), every mean takes the same number of steps, and the loop
// stops after the first step whose largest update angle over all means is below `tol`.
// The torch path's elementwise ops become one pass over a mean's K rotations: what torch
// spends there is the ~45 small ops of each step (5-10 us each), not arithmetic.
// Transcendentals come from the C library (torch uses its own vectorised ones), so values
// agree with the torch path to float rounding (below 1e-6 rad), not bit for bit. A NaN
// update (a finite rotation vector too long to square in float) keeps the loop going to
// max_iter, as torch's max() propagating NaN does.
// Quaternions are (w, x, y, z); compiled into the same library as dtw.cpp.
#include <cmath>
#include <cstdint>
#include <new>
#include <vector>

namespace {

// quat_from_rotvec
inline void quat_exp(const float* v, float* q) {
  const float theta2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
  const float theta = std::sqrt(theta2);
  const bool small = theta2 < 1e-8f;
  const float safe = small ? 1.0f : theta;
  const float half_sinc = small ? 0.5f - theta2 / 48.0f : std::sin(0.5f * safe) / safe;
  q[0] = std::cos(0.5f * theta);
  q[1] = half_sinc * v[0];
  q[2] = half_sinc * v[1];
  q[3] = half_sinc * v[2];
}

// _quat_log: angle in [0, pi], q ~ -q
inline void quat_log(const float* q_in, float* out) {
  const float sign = q_in[0] < 0.0f ? -1.0f : 1.0f;
  const float w = sign * q_in[0], x = sign * q_in[1], y = sign * q_in[2], z = sign * q_in[3];
  const float sin_half = std::sqrt(x * x + y * y + z * z);
  const float angle = 2.0f * std::atan2(sin_half, w);
  const float scale = sin_half < 1e-7f ? 2.0f / std::fmax(w, 1e-12f)
                                       : angle / std::fmax(sin_half, 1e-12f);
  out[0] = x * scale;
  out[1] = y * scale;
  out[2] = z * scale;
}

// Hamilton product a * b
inline void quat_mul(const float* a, const float* b, float* q) {
  q[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
  q[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
  q[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
  q[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
}

}  // namespace

extern "C" {

// rotvecs [n, k, 3], weights [n, k] (finite, >= 0; checked by the caller), out [n, 3],
// n >= 1, k >= 1; returns the number of steps taken, or -1 if the buffers could not be
// allocated (no C++ exception crosses the C ABI).
int64_t rts_so3_karcher_mean_f32(const float* rotvecs, const float* weights, int64_t n,
                                 int64_t k, float tol, int64_t max_iter, float* out) {
  std::vector<float> quats, norm_w, mean, total;
  try {
    quats.resize(static_cast<size_t>(n * k * 4));
    norm_w.resize(static_cast<size_t>(n * k));
    mean.resize(static_cast<size_t>(n * 4));
    total.resize(static_cast<size_t>(n));
  } catch (const std::bad_alloc&) {
    return -1;
  }
  const float tiny = 1.17549435e-38f;  // torch.finfo(float32).tiny
  for (int64_t i = 0; i < n; ++i) {
    const float* w = weights + i * k;
    float sum = 0.0f;
    int64_t best = 0;
    for (int64_t j = 0; j < k; ++j) {
      sum += w[j];
      if (w[j] > w[best]) best = j;
    }
    total[i] = sum;
    const float denom = std::fmax(sum, tiny);
    for (int64_t j = 0; j < k; ++j) {
      norm_w[i * k + j] = w[j] / denom;
      quat_exp(rotvecs + (i * k + j) * 3, quats.data() + (i * k + j) * 4);
    }
    for (int c = 0; c < 4; ++c) mean[i * 4 + c] = quats[(i * k + best) * 4 + c];
  }
  int64_t steps = 0;
  for (int64_t it = 0; it < max_iter; ++it) {
    ++steps;
    float largest = 0.0f;
    bool nan = false;
    for (int64_t i = 0; i < n; ++i) {
      float* m = mean.data() + i * 4;
      const float conj[4] = {m[0], -m[1], -m[2], -m[3]};
      float step[3] = {0.0f, 0.0f, 0.0f};
      for (int64_t j = 0; j < k; ++j) {
        float rel_q[4], rel[3];
        quat_mul(conj, quats.data() + (i * k + j) * 4, rel_q);
        quat_log(rel_q, rel);
        const float wj = norm_w[i * k + j];
        step[0] += wj * rel[0];
        step[1] += wj * rel[1];
        step[2] += wj * rel[2];
      }
      float dq[4], next[4];
      quat_exp(step, dq);
      quat_mul(m, dq, next);
      const float len = std::fmax(
          std::sqrt(next[0] * next[0] + next[1] * next[1] + next[2] * next[2] + next[3] * next[3]),
          1e-12f);
      for (int c = 0; c < 4; ++c) m[c] = next[c] / len;
      const float norm = std::sqrt(step[0] * step[0] + step[1] * step[1] + step[2] * step[2]);
      if (norm != norm) nan = true;
      largest = std::fmax(largest, norm);
    }
    if (!nan && largest < tol) break;
  }
  for (int64_t i = 0; i < n; ++i) {
    float* o = out + i * 3;
    if (total[i] > 0.0f) {
      quat_log(mean.data() + i * 4, o);
    } else {
      o[0] = o[1] = o[2] = 0.0f;
    }
  }
  return steps;
}

}  // extern "C"
