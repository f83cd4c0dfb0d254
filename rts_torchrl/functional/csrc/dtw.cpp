// Multivariate dependent DTW over batches of sequence pairs.
//
// Pairs are processed LANES at a time, one pair per SIMD lane: the min-plus recursion
// is sequential along a row, so interleaving independent pairs is what lets the
// compiler vectorise it. The local cost ||a_i - b_j||^2 is computed on the fly one
// row at a time; memory stays O(W * LANES) per thread. Groups of pairs are spread
// over threads with at::parallel_for when there are many of them.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int64_t LANES = 8;
// Groups of LANES pairs per thread task: small problems (one decision's K <= 20 candidates,
// at most 24 groups) stay on the calling thread, which is faster than waking the pool and
// does not stall when another process holds the cores.
constexpr int64_t GRAIN = 32;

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
void dtw_pairs_impl(const scalar_t* a, const scalar_t* b, scalar_t* out, int64_t pairs,
                    int64_t rows, int64_t cols, int64_t dims) {
  const int64_t groups = (pairs + LANES - 1) / LANES;
  at::parallel_for(0, groups, GRAIN, [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> at_(rows * dims * LANES), bt(cols * dims * LANES), cost(cols * LANES),
        prev(cols * LANES), cur(cols * LANES);
    for (int64_t g = begin; g < end; ++g) {
      const int64_t first = g * LANES;
      dtw_group<scalar_t>(a, b, out, first, std::min(LANES, pairs - first), rows, cols, dims,
                          at_, bt, cost, prev, cur);
    }
  });
}

}  // namespace

torch::Tensor dtw_pairs(torch::Tensor a, torch::Tensor b) {
  TORCH_CHECK(a.dim() == 3 && b.dim() == 3, "dtw_pairs expects a [P, H, D] and b [P, W, D]");
  TORCH_CHECK(a.size(0) == b.size(0) && a.size(2) == b.size(2),
              "dtw_pairs: a and b must share P and D");
  TORCH_CHECK(a.device().is_cpu() && b.device().is_cpu(), "dtw_pairs runs on CPU tensors only");
  TORCH_CHECK(a.scalar_type() == b.scalar_type(), "dtw_pairs: a and b must share a dtype");
  TORCH_CHECK(a.size(1) > 0 && b.size(1) > 0, "dtw_pairs needs non-empty sequences");
  auto ac = a.contiguous();
  auto bc = b.contiguous();
  auto out = torch::empty({ac.size(0)}, ac.options());
  if (ac.size(0) == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(ac.scalar_type(), "dtw_pairs", [&] {
    dtw_pairs_impl<scalar_t>(ac.data_ptr<scalar_t>(), bc.data_ptr<scalar_t>(),
                             out.data_ptr<scalar_t>(), ac.size(0), ac.size(1), bc.size(1),
                             ac.size(2));
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("dtw_pairs", &dtw_pairs, "DTW distances of P sequence pairs: [P,H,D], [P,W,D] -> [P]");
}
