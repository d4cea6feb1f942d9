// Fused multi-resolution hash encoding for CPU (OpenMP).
//
// Reproduces neuralsurf.encoding.hashgrid.hash_encode exactly (same float32 arithmetic, same
// uint32 hash), for the case where no gradient with respect to the points is needed
// (numerical SDF gradients): forward, and backward to the table.
//
// forward:  out[p, l*F + f] = mask[l] * sum_c w_c(p, l) * table[offsets[l] + idx_c(p, l), f]
// backward: grad_table[offsets[l] + idx_c, f] += mask[l] * w_c * grad_out[p, l*F + f]
// The levels lie end to end in the (N, F) table, level l in rows offsets[l]..offsets[l+1]
// (a power of two of them where it is hashed).
// The backward pass parallelises over levels, so no two threads write the same row.
//
// The table's rows are read (and written) at random, so each level of each point waits for
// memory. Both passes work level by level over blocks of points and prefetch the corners of
// the next block while they use the current one, with the same arithmetic in the same order.
// On a 2-core CPU: `bench/encoding.py --levels 12` 1.1-1.3M points/s forward + backward
// against 0.45-0.57M, and a DTU training step resumed at step 4010 134 ms against 195 ms.

#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;

struct Corners {
  int64_t idx[8];
  float w[8];
};

inline void corners(const float* x, int64_t res, bool dense, int64_t table_size, Corners& c) {
  int64_t base[3];
  float frac[3];
  const float r = static_cast<float>(res);
  for (int d = 0; d < 3; ++d) {
    const float pos = x[d] * r;
    int64_t b = static_cast<int64_t>(std::floor(pos));
    b = b < 0 ? 0 : b;
    b = b > res - 1 ? res - 1 : b;
    base[d] = b;
    frac[d] = pos - static_cast<float>(b);
  }
  const int64_t stride = res + 1;
  for (int k = 0; k < 8; ++k) {
    const int64_t i = base[0] + (k & 1), j = base[1] + ((k >> 1) & 1), l = base[2] + ((k >> 2) & 1);
    int64_t index;
    if (dense) {
      // A dense level's grid fits the table: the index is already in range.
      index = i + stride * (j + stride * l);
    } else {
      const uint32_t h = static_cast<uint32_t>(i) ^ (static_cast<uint32_t>(j) * kPrime1) ^
                         (static_cast<uint32_t>(l) * kPrime2);
      // The table size is a power of two: the modulo is a mask.
      index = static_cast<int64_t>(h & static_cast<uint32_t>(table_size - 1));
    }
    c.idx[k] = index;
    // Same evaluation order as the reference: product over x, y, z of (frac or 1 - frac).
    const float wx = (k & 1) ? frac[0] : 1.0f - frac[0];
    const float wy = ((k >> 1) & 1) ? frac[1] : 1.0f - frac[1];
    const float wz = ((k >> 2) & 1) ? frac[2] : 1.0f - frac[2];
    c.w[k] = wx * wy * wz;
  }
}

// Per-level settings as contiguous tensors of the types the loops read.
struct Levels {
  torch::Tensor res, dense, offsets, mask;
  Levels(const torch::Tensor& r, const torch::Tensor& d, const torch::Tensor& o,
         const torch::Tensor& m, int64_t rows)
      : res(r.to(torch::kInt64).contiguous()),
        dense(d.to(torch::kBool).contiguous()),
        offsets(o.to(torch::kInt64).contiguous()),
        mask(m.to(torch::kFloat32).contiguous()) {
    const int64_t levels = res.size(0);
    TORCH_CHECK(offsets.size(0) == levels + 1, "offsets must hold one entry per level and one");
    const int64_t* op = offsets.data_ptr<int64_t>();
    const bool* dp = dense.data_ptr<bool>();
    TORCH_CHECK(op[0] == 0 && op[levels] == rows, "the offsets must span the table's rows");
    for (int64_t l = 0; l < levels; ++l) {
      const int64_t n = op[l + 1] - op[l];
      TORCH_CHECK(dp[l] || (n > 0 && (n & (n - 1)) == 0),
                  "a hashed level's table size must be a power of two");
    }
  }
  // Rows of level l: its hash modulus where it is hashed.
  int64_t rows(int64_t l) const {
    const int64_t* op = offsets.data_ptr<int64_t>();
    return op[l + 1] - op[l];
  }
};

// Points per block of the prefetch pipeline, and per parallel chunk of the forward pass.
constexpr int64_t kBlock = 32;
constexpr int64_t kChunk = 1024;

// Corners of level l for the points [p0, min(p0 + kBlock, end)), their rows prefetched
// (for writing when Write is set).
template <bool Write>
inline void prepare(const float* xp, int64_t p0, int64_t end, int64_t res, bool dense,
                    int64_t tsize, const float* rows, int64_t feats, Corners* cs) {
  const int64_t p1 = std::min(end, p0 + kBlock);
  for (int64_t p = p0; p < p1; ++p) {
    corners(xp + 3 * p, res, dense, tsize, cs[p - p0]);
    for (int k = 0; k < 8; ++k) __builtin_prefetch(rows + cs[p - p0].idx[k] * feats, Write);
  }
}

// body(p, corners of p) for the points [begin, end) in order, at one level: block by block,
// the next block's corners computed and its rows prefetched before the current block's use.
template <bool Write, typename Body>
inline void visit(const float* xp, int64_t begin, int64_t end, int64_t res, bool dense,
                  int64_t tsize, const float* rows, int64_t feats, Body body) {
  Corners cs[2][kBlock];
  if (begin < end) prepare<Write>(xp, begin, end, res, dense, tsize, rows, feats, cs[0]);
  for (int64_t p0 = begin, cur = 0; p0 < end; p0 += kBlock, cur ^= 1) {
    if (p0 + kBlock < end)
      prepare<Write>(xp, p0 + kBlock, end, res, dense, tsize, rows, feats, cs[cur ^ 1]);
    for (int64_t p = p0; p < std::min(end, p0 + kBlock); ++p) body(p, cs[cur][p - p0]);
  }
}

}  // namespace

torch::Tensor hash_forward(torch::Tensor x, torch::Tensor table, torch::Tensor resolutions,
                           torch::Tensor dense, torch::Tensor offsets, torch::Tensor mask) {
  TORCH_CHECK(x.dtype() == torch::kFloat32 && table.dtype() == torch::kFloat32,
              "hash_forward expects float32");
  x = x.contiguous();
  table = table.contiguous();
  const Levels lv(resolutions, dense, offsets, mask, table.size(0));
  const int64_t n = x.size(0), levels = lv.res.size(0), feats = table.size(1);
  // Every entry is written below (an inactive level's as zeros): no zero-fill first.
  auto out = torch::empty({n, levels * feats}, x.options());
  const float* xp = x.data_ptr<float>();
  const float* tp = table.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const int64_t* rp = lv.res.data_ptr<int64_t>();
  const bool* dp = lv.dense.data_ptr<bool>();
  const int64_t* offp = lv.offsets.data_ptr<int64_t>();
  const float* mp = lv.mask.data_ptr<float>();
  const int64_t chunks = (n + kChunk - 1) / kChunk;
#pragma omp parallel for schedule(static)
  for (int64_t ch = 0; ch < chunks; ++ch) {
    const int64_t q0 = ch * kChunk, q1 = std::min(n, q0 + kChunk);
    for (int64_t l = 0; l < levels; ++l) {
      if (mp[l] == 0.0f) {
        for (int64_t p = q0; p < q1; ++p)
          std::fill_n(op + p * levels * feats + l * feats, feats, 0.0f);
        continue;
      }
      const float* tl = tp + offp[l] * feats;
      const int64_t rows = lv.rows(l);
      visit<false>(xp, q0, q1, rp[l], dp[l], rows, tl, feats, [&](int64_t p, const Corners& c) {
        float* o = op + p * levels * feats + l * feats;
        for (int64_t f = 0; f < feats; ++f) {
          float acc = 0.0f;
          for (int k = 0; k < 8; ++k) acc += tl[c.idx[k] * feats + f] * c.w[k];
          o[f] = acc * mp[l];
        }
      });
    }
  }
  return out;
}

torch::Tensor hash_backward(torch::Tensor grad_out, torch::Tensor x, torch::Tensor table_shape_ref,
                            torch::Tensor resolutions, torch::Tensor dense, torch::Tensor offsets,
                            torch::Tensor mask) {
  grad_out = grad_out.contiguous().to(torch::kFloat32);
  x = x.contiguous();
  const int64_t n_rows = table_shape_ref.size(0), feats = table_shape_ref.size(1);
  const Levels lv(resolutions, dense, offsets, mask, n_rows);
  const int64_t n = x.size(0), levels = lv.res.size(0);
  // Each level's rows are zeroed by the thread that then adds into them.
  auto grad = torch::empty({n_rows, feats}, x.options());
  const float* xp = x.data_ptr<float>();
  const float* gp = grad_out.data_ptr<float>();
  float* gt = grad.data_ptr<float>();
  const int64_t* rp = lv.res.data_ptr<int64_t>();
  const bool* dp = lv.dense.data_ptr<bool>();
  const int64_t* offp = lv.offsets.data_ptr<int64_t>();
  const float* mp = lv.mask.data_ptr<float>();
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < levels; ++l) {
    float* gl = gt + offp[l] * feats;
    const int64_t rows = lv.rows(l);
    std::fill_n(gl, rows * feats, 0.0f);
    if (mp[l] == 0.0f) continue;
    visit<true>(xp, 0, n, rp[l], dp[l], rows, gl, feats, [&](int64_t p, const Corners& c) {
      const float* g = gp + p * levels * feats + l * feats;
      for (int k = 0; k < 8; ++k) {
        const float wk = c.w[k] * mp[l];
        for (int64_t f = 0; f < feats; ++f) gl[c.idx[k] * feats + f] += wk * g[f];
      }
    });
  }
  return grad;
}
