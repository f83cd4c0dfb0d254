// The float16 pre-scan of SuccessMemory's exact search (rts_torchrl/memory/float16_keys.py),
// in one call: the scores of one float32 query against a float16 copy of every stored key
// (half the bytes the float32 scan reads), a bound of each score's distance from the float32
// similarity (the float16 rounding of the key, measured per row, and the float rounding of
// both sums), then the float32 similarities of only the rows whose upper bound reaches the
// k-th best lower bound, and their top k. Every row of the float32 top k is among those rows,
// so the result is the exact search's. Compiled into the same library as dtw.cpp.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <new>
#include <queue>
#include <utility>
#include <vector>

#if defined(__AVX2__) && defined(__F16C__) && defined(__FMA__)
#include <immintrin.h>
#define RTS_F16_SIMD 1
#endif

namespace {

// IEEE binary16 bits -> float (exact; subnormals, infinities and NaN included).
inline float half_to_float(uint16_t h) {
  const uint32_t sign = static_cast<uint32_t>(h & 0x8000u) << 16;
  uint32_t exp = (h >> 10) & 0x1fu, man = h & 0x3ffu, bits;
  if (exp == 0x1fu) {
    bits = sign | 0x7f800000u | (man << 13);
  } else if (exp != 0) {
    bits = sign | ((exp + 112u) << 23) | (man << 13);
  } else if (man == 0) {
    bits = sign;
  } else {  // subnormal: normalise
    exp = 113u;
    while ((man & 0x400u) == 0) {
      man <<= 1;
      --exp;
    }
    bits = sign | (exp << 23) | ((man & 0x3ffu) << 13);
  }
  float out;
  std::memcpy(&out, &bits, sizeof out);
  return out;
}

// sum_j float(row[j]) * query[j] in float: 16 lanes, then the lanes in order, then the tail.
inline float dot_f16(const uint16_t* row, const float* query, int64_t d) {
  int64_t j = 0;
  float acc = 0.0f;
#ifdef RTS_F16_SIMD
  __m256 a0 = _mm256_setzero_ps(), a1 = _mm256_setzero_ps();
  for (; j + 16 <= d; j += 16) {
    const __m256 x0 = _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(row + j)));
    const __m256 x1 =
        _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(row + j + 8)));
    a0 = _mm256_fmadd_ps(x0, _mm256_loadu_ps(query + j), a0);
    a1 = _mm256_fmadd_ps(x1, _mm256_loadu_ps(query + j + 8), a1);
  }
  alignas(32) float lanes[8];
  _mm256_store_ps(lanes, _mm256_add_ps(a0, a1));
  for (float v : lanes) acc += v;
#endif
  for (; j < d; ++j) acc += half_to_float(row[j]) * query[j];
  return acc;
}

// dot_f16 of four consecutive rows at once (each with its own two accumulators, so eight
// independent chains keep the FMA units busy instead of waiting on one sum's latency); each
// row's score is summed in dot_f16's order, so out[r] == dot_f16(rows + r * d, query, d).
inline void dot_f16_x4(const uint16_t* rows, const float* query, int64_t d, float* out) {
#ifdef RTS_F16_SIMD
  const uint16_t* r0 = rows;
  const uint16_t* r1 = rows + d;
  const uint16_t* r2 = rows + 2 * d;
  const uint16_t* r3 = rows + 3 * d;
  __m256 a00 = _mm256_setzero_ps(), a01 = _mm256_setzero_ps();
  __m256 a10 = _mm256_setzero_ps(), a11 = _mm256_setzero_ps();
  __m256 a20 = _mm256_setzero_ps(), a21 = _mm256_setzero_ps();
  __m256 a30 = _mm256_setzero_ps(), a31 = _mm256_setzero_ps();
  int64_t j = 0;
  for (; j + 16 <= d; j += 16) {
    const __m256 q0 = _mm256_loadu_ps(query + j), q1 = _mm256_loadu_ps(query + j + 8);
#define RTS_F16_LANES(r, a0, a1)                                                             \
  a0 = _mm256_fmadd_ps(                                                                      \
      _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(r + j))), q0, a0);    \
  a1 = _mm256_fmadd_ps(                                                                      \
      _mm256_cvtph_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(r + j + 8))), q1, a1);
    RTS_F16_LANES(r0, a00, a01)
    RTS_F16_LANES(r1, a10, a11)
    RTS_F16_LANES(r2, a20, a21)
    RTS_F16_LANES(r3, a30, a31)
#undef RTS_F16_LANES
  }
  const __m256 sums[4] = {_mm256_add_ps(a00, a01), _mm256_add_ps(a10, a11),
                          _mm256_add_ps(a20, a21), _mm256_add_ps(a30, a31)};
  const uint16_t* starts[4] = {r0, r1, r2, r3};
  for (int r = 0; r < 4; ++r) {
    alignas(32) float lanes[8];
    _mm256_store_ps(lanes, sums[r]);
    float acc = 0.0f;
    for (float v : lanes) acc += v;
    for (int64_t t = j; t < d; ++t) acc += half_to_float(starts[r][t]) * query[t];
    out[r] = acc;
  }
#else
  for (int r = 0; r < 4; ++r) out[r] = dot_f16(rows + r * d, query, d);
#endif
}

// The same for a float32 row.
inline float dot_f32(const float* row, const float* query, int64_t d) {
  int64_t j = 0;
  float acc = 0.0f;
#ifdef RTS_F16_SIMD
  __m256 a0 = _mm256_setzero_ps(), a1 = _mm256_setzero_ps();
  for (; j + 16 <= d; j += 16) {
    a0 = _mm256_fmadd_ps(_mm256_loadu_ps(row + j), _mm256_loadu_ps(query + j), a0);
    a1 = _mm256_fmadd_ps(_mm256_loadu_ps(row + j + 8), _mm256_loadu_ps(query + j + 8), a1);
  }
  alignas(32) float lanes[8];
  _mm256_store_ps(lanes, _mm256_add_ps(a0, a1));
  for (float v : lanes) acc += v;
#endif
  for (; j < d; ++j) acc += row[j] * query[j];
  return acc;
}

// dot_f32 of four rows (any four: their starts are given) at once, each summed in dot_f32's
// order: out[r] == dot_f32(rows[r], query, d).
inline void dot_f32_x4(const float* const rows[4], const float* query, int64_t d, float* out) {
#ifdef RTS_F16_SIMD
  __m256 acc[4][2];
  for (int r = 0; r < 4; ++r) acc[r][0] = acc[r][1] = _mm256_setzero_ps();
  int64_t j = 0;
  for (; j + 16 <= d; j += 16) {
    const __m256 q0 = _mm256_loadu_ps(query + j), q1 = _mm256_loadu_ps(query + j + 8);
    for (int r = 0; r < 4; ++r) {
      acc[r][0] = _mm256_fmadd_ps(_mm256_loadu_ps(rows[r] + j), q0, acc[r][0]);
      acc[r][1] = _mm256_fmadd_ps(_mm256_loadu_ps(rows[r] + j + 8), q1, acc[r][1]);
    }
  }
  for (int r = 0; r < 4; ++r) {
    alignas(32) float lanes[8];
    _mm256_store_ps(lanes, _mm256_add_ps(acc[r][0], acc[r][1]));
    float sum = 0.0f;
    for (float v : lanes) sum += v;
    for (int64_t t = j; t < d; ++t) sum += rows[r][t] * query[t];
    out[r] = sum;
  }
#else
  for (int r = 0; r < 4; ++r) out[r] = dot_f32(rows[r], query, d);
#endif
}

}  // namespace

extern "C" {

// codes [n, d] float16 bits (rows contiguous), query [d] float32; writes out[i] = the float16
// score of row i (dot_f16).
void rts_f16_scores(const uint16_t* codes, const float* query, int64_t n, int64_t d,
                    float* out) {
  int64_t i = 0;
  for (; i + 4 <= n; i += 4) dot_f16_x4(codes + i * d, query, d, out + i);
  for (; i < n; ++i) out[i] = dot_f16(codes + i * d, query, d);
}

// The exact top k of one query over n float32 keys [n, d] (rows contiguous), found through
// their float16 copy codes [n, d] with per-row errors (norm of key - float16(key)) and norms
// (of the key), both upper bounds. valid [n] (0/1 bytes) or null. The bound of a score is
// query_norm * (error + gamma * (2 * norm + error)) + 1e-7 with gamma = d * 2^-24 * 1.01.
// Writes sims [k] (float32 similarities, dot_f32) and rows [k], best first (equal
// similarities: lower row first). Returns the number of rows reranked (>= k); -1 where more
// than max_rerank rows would be (nothing written), -2 for a non-finite score, -3 for fewer
// than k valid rows, -4 if a work buffer could not be allocated.
int64_t rts_f16_topk(const uint16_t* codes, const float* errors, const float* norms,
                     const float* keys, const uint8_t* valid, const float* query, int64_t n,
                     int64_t d, float query_norm, int64_t k, int64_t max_rerank, float* sims,
                     int64_t* rows) {
  if (k < 1) return -3;
  try {
    // the bound and s +- b in double: their own rounding cannot shrink the interval
    const double gamma = static_cast<double>(d) * 5.9604644775390625e-08 * 1.01;
    std::vector<double> upper(static_cast<size_t>(n));
    // the k largest lower bounds (a min-heap): its top is the floor once it holds k
    std::priority_queue<double, std::vector<double>, std::greater<double>> best;
    std::vector<float> scores(static_cast<size_t>(n));
    rts_f16_scores(codes, query, n, d, scores.data());
    int64_t usable = 0;
    for (int64_t i = 0; i < n; ++i) {
      const float s = scores[i];
      if (!std::isfinite(s)) return -2;
      if (valid != nullptr && !valid[i]) {
        upper[i] = -INFINITY;
        continue;
      }
      ++usable;
      const double e = errors[i];
      const double b = query_norm * (e + gamma * (2.0 * norms[i] + e)) + 1e-7;
      upper[i] = s + b;
      const double low = s - b;
      if (static_cast<int64_t>(best.size()) < k) {
        best.push(low);
      } else if (low > best.top()) {
        best.pop();
        best.push(low);
      }
    }
    if (usable < k) return -3;
    const double floor = best.top();
    std::vector<int64_t> found;
    for (int64_t i = 0; i < n; ++i) {
      if (upper[i] >= floor) {
        if (static_cast<int64_t>(found.size()) >= max_rerank) return -1;
        found.push_back(i);
      }
    }
    std::vector<std::pair<float, int64_t>> ranked(found.size());
    const size_t whole = found.size() - found.size() % 4;
    for (size_t f = 0; f < whole; f += 4) {
      const float* starts[4];
      float got[4];
      for (int r = 0; r < 4; ++r) starts[r] = keys + found[f + r] * d;
      dot_f32_x4(starts, query, d, got);
      for (int r = 0; r < 4; ++r) ranked[f + r] = {got[r], found[f + r]};
    }
    for (size_t f = whole; f < found.size(); ++f)
      ranked[f] = {dot_f32(keys + found[f] * d, query, d), found[f]};
    std::partial_sort(ranked.begin(), ranked.begin() + k, ranked.end(),
                      [](const std::pair<float, int64_t>& a, const std::pair<float, int64_t>& b) {
                        return a.first > b.first || (a.first == b.first && a.second < b.second);
                      });
    for (int64_t j = 0; j < k; ++j) {
      sims[j] = ranked[j].first;
      rows[j] = ranked[j].second;
    }
    return static_cast<int64_t>(found.size());
  } catch (const std::bad_alloc&) {
    return -4;
  }
}

}  // extern "C"
