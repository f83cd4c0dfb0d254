// Multivariate dependent DTW over batches of sequence pairs.
//
// A plain C ABI over contiguous float / double buffers, loaded with ctypes: no torch or
// Python headers, so it compiles in about a second (a torch extension parses ATen and
// pybind11 for ~30-60 s) and does not depend on the torch or Python ABI.
//
// Pairs are processed LANES at a time, one pair per SIMD lane: the min-plus recursion
// is sequential along a row, so interleaving independent pairs is what lets the
// compiler vectorise it. The local cost ||a_i - b_j||^2 is computed on the fly one
// row at a time; memory stays O(W * LANES) per thread. Groups of pairs are spread over
// up to `threads` std::threads (torch.get_num_threads()) only when there are many of them;
// no OpenMP: built with -fopenmp the same loop ran ~15% slower even on one thread.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

#ifdef __AVX__
#include <immintrin.h>
#endif

namespace {

constexpr int64_t LANES = 8;
// Work per thread, in DTW cells (pairs * rows * cols): a problem below it stays on the
// calling thread, which is faster than starting threads and cannot stall behind another
// process holding the other cores. One decision's K <= 20 candidates of H = 50 steps are
// 190 * 2500 = 475,000 cells: one thread. 2^21 cells take ~2-3 ms on one core.
constexpr int64_t CELLS_PER_THREAD = int64_t(1) << 21;

int64_t dtw_workers(int64_t pairs, int64_t rows, int64_t cols, int64_t threads) {
  const int64_t groups = (pairs + LANES - 1) / LANES;
  const int64_t cells = pairs * rows * cols;
  const int64_t by_work = (cells + CELLS_PER_THREAD - 1) / CELLS_PER_THREAD;
  return std::max<int64_t>(1, std::min<int64_t>({threads, by_work, groups}));
}

// The local costs ||a_i - b_j||^2 of one row i against every column j, LANES pairs at a
// time (cost[j * LANES + l]), summed over the dims in order.
template <typename scalar_t>
void cost_row(const scalar_t* ai, const scalar_t* bt, scalar_t* cost, int64_t cols,
              int64_t dims) {
  for (int64_t j = 0; j < cols; ++j) {
    const scalar_t* bj = bt + j * dims * LANES;
    scalar_t acc[LANES] = {};
    for (int64_t d = 0; d < dims; ++d) {
      for (int64_t l = 0; l < LANES; ++l) {
        const scalar_t diff = ai[d * LANES + l] - bj[d * LANES + l];
        acc[l] += diff * diff;
      }
    }
    for (int64_t l = 0; l < LANES; ++l) cost[j * LANES + l] = acc[l];
  }
}

#ifdef __AVX__
// The float costs with the eight lanes in one register and four columns at a time: each
// cell's sum is a chain of dependent adds, so four independent chains fill the pipeline
// where one waited on its own latency. The same arithmetic as the generic loop (the
// square rounds before it is added, in the order of the dims: no fused multiply-add).
template <>
__attribute__((optimize("fp-contract=off")))
void cost_row<float>(const float* ai, const float* bt, float* cost, int64_t cols,
                     int64_t dims) {
  static_assert(LANES == 8, "one __m256 per lane group");
  const int64_t stride = dims * LANES;
  int64_t j = 0;
  for (; j + 4 <= cols; j += 4) {
    const float* b = bt + j * stride;
    __m256 c0 = _mm256_setzero_ps(), c1 = _mm256_setzero_ps();
    __m256 c2 = _mm256_setzero_ps(), c3 = _mm256_setzero_ps();
    for (int64_t d = 0; d < dims; ++d) {
      const __m256 x = _mm256_loadu_ps(ai + d * LANES);
      const __m256 e0 = _mm256_sub_ps(x, _mm256_loadu_ps(b + d * LANES));
      const __m256 e1 = _mm256_sub_ps(x, _mm256_loadu_ps(b + stride + d * LANES));
      const __m256 e2 = _mm256_sub_ps(x, _mm256_loadu_ps(b + 2 * stride + d * LANES));
      const __m256 e3 = _mm256_sub_ps(x, _mm256_loadu_ps(b + 3 * stride + d * LANES));
      c0 = _mm256_add_ps(c0, _mm256_mul_ps(e0, e0));
      c1 = _mm256_add_ps(c1, _mm256_mul_ps(e1, e1));
      c2 = _mm256_add_ps(c2, _mm256_mul_ps(e2, e2));
      c3 = _mm256_add_ps(c3, _mm256_mul_ps(e3, e3));
    }
    _mm256_storeu_ps(cost + j * LANES, c0);
    _mm256_storeu_ps(cost + (j + 1) * LANES, c1);
    _mm256_storeu_ps(cost + (j + 2) * LANES, c2);
    _mm256_storeu_ps(cost + (j + 3) * LANES, c3);
  }
  for (; j < cols; ++j) {
    const float* bj = bt + j * stride;
    __m256 c = _mm256_setzero_ps();
    for (int64_t d = 0; d < dims; ++d) {
      const __m256 e = _mm256_sub_ps(_mm256_loadu_ps(ai + d * LANES), _mm256_loadu_ps(bj + d * LANES));
      c = _mm256_add_ps(c, _mm256_mul_ps(e, e));
    }
    _mm256_storeu_ps(cost + j * LANES, c);
  }
}
#endif

// One row of the min-plus recursion, LANES pairs at a time: cur[j] = cost[j] + min(prev[j],
// prev[j - 1], cur[j - 1]) (the first row, prev == nullptr: the running sum of the costs).
template <typename scalar_t>
void min_plus_row(const scalar_t* prev, const scalar_t* cost, scalar_t* cur, int64_t cols) {
  if (prev == nullptr) {
    for (int64_t l = 0; l < LANES; ++l) cur[l] = cost[l];
    for (int64_t j = 1; j < cols; ++j)
      for (int64_t l = 0; l < LANES; ++l)
        cur[j * LANES + l] = cur[(j - 1) * LANES + l] + cost[j * LANES + l];
    return;
  }
  for (int64_t l = 0; l < LANES; ++l) cur[l] = prev[l] + cost[l];
  for (int64_t j = 1; j < cols; ++j) {
    for (int64_t l = 0; l < LANES; ++l) {
      const scalar_t diag = std::min(prev[j * LANES + l], prev[(j - 1) * LANES + l]);
      cur[j * LANES + l] = cost[j * LANES + l] + std::min(diag, cur[(j - 1) * LANES + l]);
    }
  }
}

#ifdef __AVX__
// The float recursion with the eight lanes in one register (the costs are sums of squares
// of finite values: no NaN, no -0, so the vector min gives std::min's values).
template <>
void min_plus_row<float>(const float* prev, const float* cost, float* cur, int64_t cols) {
  __m256 left = _mm256_loadu_ps(cost);
  if (prev == nullptr) {
    _mm256_storeu_ps(cur, left);
    for (int64_t j = 1; j < cols; ++j) {
      left = _mm256_add_ps(left, _mm256_loadu_ps(cost + j * LANES));
      _mm256_storeu_ps(cur + j * LANES, left);
    }
    return;
  }
  __m256 up_left = _mm256_loadu_ps(prev);
  left = _mm256_add_ps(up_left, left);
  _mm256_storeu_ps(cur, left);
  for (int64_t j = 1; j < cols; ++j) {
    const __m256 up = _mm256_loadu_ps(prev + j * LANES);
    const __m256 diag = _mm256_min_ps(up, up_left);
    left = _mm256_add_ps(_mm256_loadu_ps(cost + j * LANES), _mm256_min_ps(diag, left));
    _mm256_storeu_ps(cur + j * LANES, left);
    up_left = up;
  }
}
#endif

template <typename scalar_t>
void dtw_group(const scalar_t* a, const scalar_t* b, scalar_t* out, int64_t first,
               int64_t count, int64_t rows, int64_t cols, int64_t dims,
               std::vector<scalar_t>& at, std::vector<scalar_t>& bt,
               std::vector<scalar_t>& cost, std::vector<scalar_t>& prev,
               std::vector<scalar_t>& cur) {
  // Interleave: at[(i * dims + d) * LANES + l], bt[(j * dims + d) * LANES + l].
  for (int64_t l = 0; l < LANES; ++l) {
    const int64_t p = first + std::min(l, count - 1);  // pad lanes repeat the last pair
    const scalar_t* ap = a + p * rows * dims;
    const scalar_t* bp = b + p * cols * dims;
    for (int64_t x = 0; x < rows * dims; ++x) at[x * LANES + l] = ap[x];
    for (int64_t x = 0; x < cols * dims; ++x) bt[x * LANES + l] = bp[x];
  }
  for (int64_t i = 0; i < rows; ++i) {
    const scalar_t* ai = at.data() + i * dims * LANES;
    cost_row<scalar_t>(ai, bt.data(), cost.data(), cols, dims);
    min_plus_row<scalar_t>(i == 0 ? nullptr : prev.data(), cost.data(), cur.data(), cols);
    std::swap(prev, cur);
  }
  for (int64_t l = 0; l < count; ++l) out[first + l] = std::sqrt(prev[(cols - 1) * LANES + l]);
}

template <typename scalar_t>
void dtw_range(const scalar_t* a, const scalar_t* b, scalar_t* out, int64_t pairs, int64_t rows,
               int64_t cols, int64_t dims, int64_t g_begin, int64_t g_end) {
  std::vector<scalar_t> at(rows * dims * LANES), bt(cols * dims * LANES), cost(cols * LANES),
      prev(cols * LANES), cur(cols * LANES);
  for (int64_t g = g_begin; g < g_end; ++g) {
    const int64_t first = g * LANES;
    dtw_group<scalar_t>(a, b, out, first, std::min(LANES, pairs - first), rows, cols, dims, at,
                        bt, cost, prev, cur);
  }
}

template <typename scalar_t>
void dtw_pairs_impl(const scalar_t* a, const scalar_t* b, scalar_t* out, int64_t pairs,
                    int64_t rows, int64_t cols, int64_t dims, int threads) {
  const int64_t groups = (pairs + LANES - 1) / LANES;
  const int64_t workers = dtw_workers(pairs, rows, cols, threads);
  if (workers == 1) {
    dtw_range<scalar_t>(a, b, out, pairs, rows, cols, dims, 0, groups);
    return;
  }
  const int64_t per = (groups + workers - 1) / workers;
  std::vector<std::thread> pool;
  for (int64_t w = 1; w < workers; ++w) {
    pool.emplace_back(dtw_range<scalar_t>, a, b, out, pairs, rows, cols, dims, w * per,
                      std::min(groups, (w + 1) * per));
  }
  dtw_range<scalar_t>(a, b, out, pairs, rows, cols, dims, 0, std::min(groups, per));
  for (auto& t : pool) t.join();
}

// Numpy-convention median of the `count` values in `v` (reordered): the mean of the two
// middle values for an even count, as 0.5 * (lo + hi) in float like torch's masked median.
float median_of(float* v, int64_t count) {
  std::sort(v, v + count);
  const int64_t last = count - 1, lo = last / 2;
  return 0.5f * (v[lo] + v[last - lo]);
}

// The DTW consistency filter of one decision batch, with the arithmetic of the torch path
// (functional/dtw.py::consistency_filter): distances of the valid pairs, r_i the median
// over i's valid peers, keep_i = r_i <= med(r) + kappa * MAD(r) where 3 or more are valid.
// No contraction into fused multiply-adds: med + kappa * mad rounds twice, as in torch.
__attribute__((optimize("fp-contract=off")))
void consistency_filter_f32(const float* chunks, const uint8_t* mask, int64_t batch,
                            int64_t k, int64_t rows, int64_t dims, float kappa, float* r_out,
                            uint8_t* keep_out) {
  const int64_t step = rows * dims;
  std::vector<int64_t> valid;
  std::vector<float> a, b, dist, peers, scores, dev, matrix;
  for (int64_t e = 0; e < batch; ++e) {
    const float* ce = chunks + e * k * step;
    const uint8_t* me = mask + e * k;
    float* re = r_out + e * k;
    uint8_t* ke = keep_out + e * k;
    valid.clear();
    for (int64_t i = 0; i < k; ++i) {
      re[i] = 0.0f;
      ke[i] = me[i];
      if (me[i]) valid.push_back(i);
    }
    const int64_t n = static_cast<int64_t>(valid.size());
    if (n < 2) continue;
    const int64_t pairs = n * (n - 1) / 2;
    a.resize(pairs * step);
    b.resize(pairs * step);
    dist.resize(pairs);
    int64_t p = 0;
    for (int64_t x = 0; x < n; ++x) {
      for (int64_t y = x + 1; y < n; ++y, ++p) {
        std::copy(ce + valid[x] * step, ce + (valid[x] + 1) * step, a.begin() + p * step);
        std::copy(ce + valid[y] * step, ce + (valid[y] + 1) * step, b.begin() + p * step);
      }
    }
    dtw_range<float>(a.data(), b.data(), dist.data(), pairs, rows, rows, dims, 0,
                     (pairs + LANES - 1) / LANES);
    matrix.assign(n * n, 0.0f);
    p = 0;
    for (int64_t x = 0; x < n; ++x)
      for (int64_t y = x + 1; y < n; ++y, ++p) matrix[x * n + y] = matrix[y * n + x] = dist[p];
    scores.resize(n);
    for (int64_t x = 0; x < n; ++x) {
      peers.clear();
      for (int64_t y = 0; y < n; ++y)
        if (y != x) peers.push_back(matrix[x * n + y]);
      scores[x] = median_of(peers.data(), n - 1);
      re[valid[x]] = scores[x];
    }
    if (n < 3) continue;  // fewer than 3 valid candidates: every valid one is kept
    peers.assign(scores.begin(), scores.end());
    const float med = median_of(peers.data(), n);
    dev.resize(n);
    for (int64_t x = 0; x < n; ++x) dev[x] = std::fabs(scores[x] - med);
    const float mad = median_of(dev.data(), n);
    const float spread = kappa * mad;
    const float bound = med + spread;
    for (int64_t x = 0; x < n; ++x) ke[valid[x]] = scores[x] <= bound;
  }
}

}  // namespace

extern "C" {

// Bumped whenever a signature below changes; the loader refuses a library of another version.
int rts_dtw_abi_version() { return 7; }

// Threads the kernel uses for `pairs` pairs of rows x cols steps given at most `threads`.
int64_t rts_dtw_workers(int64_t pairs, int64_t rows, int64_t cols, int64_t threads) {
  return dtw_workers(pairs, rows, cols, threads);
}

// DTW distances of `pairs` pairs: a [pairs, rows, dims], b [pairs, cols, dims] (C-contiguous)
// -> out [pairs]; rows, cols >= 1. `threads` caps the threads used for big batches.
void rts_dtw_pairs_f32(const float* a, const float* b, float* out, int64_t pairs, int64_t rows,
                       int64_t cols, int64_t dims, int threads) {
  dtw_pairs_impl<float>(a, b, out, pairs, rows, cols, dims, threads);
}

void rts_dtw_pairs_f64(const double* a, const double* b, double* out, int64_t pairs,
                       int64_t rows, int64_t cols, int64_t dims, int threads) {
  dtw_pairs_impl<double>(a, b, out, pairs, rows, cols, dims, threads);
}

// The DTW consistency filter: chunks [batch, k, rows, dims] (C-contiguous, the valid ones
// finite), mask [batch, k] (0/1) -> r [batch, k] (0 where invalid or without a valid peer),
// keep [batch, k] (0/1). One thread (a decision's problem is small).
void rts_dtw_consistency_filter_f32(const float* chunks, const uint8_t* mask, int64_t batch,
                                    int64_t k, int64_t rows, int64_t dims, float kappa,
                                    float* r_out, uint8_t* keep_out) {
  consistency_filter_f32(chunks, mask, batch, k, rows, dims, kappa, r_out, keep_out);
}

}  // extern "C"
