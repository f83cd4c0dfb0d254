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
    for (int64_t j = 0; j < cols; ++j) {
      const scalar_t* bj = bt.data() + j * dims * LANES;
      scalar_t acc[LANES] = {};
      for (int64_t d = 0; d < dims; ++d) {
        for (int64_t l = 0; l < LANES; ++l) {
          const scalar_t diff = ai[d * LANES + l] - bj[d * LANES + l];
          acc[l] += diff * diff;
        }
      }
      for (int64_t l = 0; l < LANES; ++l) cost[j * LANES + l] = acc[l];
    }
    if (i == 0) {
      for (int64_t l = 0; l < LANES; ++l) cur[l] = cost[l];
      for (int64_t j = 1; j < cols; ++j)
        for (int64_t l = 0; l < LANES; ++l)
          cur[j * LANES + l] = cur[(j - 1) * LANES + l] + cost[j * LANES + l];
    } else {
      for (int64_t l = 0; l < LANES; ++l) cur[l] = prev[l] + cost[l];
      for (int64_t j = 1; j < cols; ++j) {
        for (int64_t l = 0; l < LANES; ++l) {
          const scalar_t diag = std::min(prev[j * LANES + l], prev[(j - 1) * LANES + l]);
          cur[j * LANES + l] = cost[j * LANES + l] + std::min(diag, cur[(j - 1) * LANES + l]);
        }
      }
    }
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

}  // namespace

extern "C" {

// Bumped whenever a signature below changes; the loader refuses a library of another version.
int rts_dtw_abi_version() { return 2; }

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

}  // extern "C"
