// CPU kernel of MSDeformAttn: one pass over (batch, head, query) items, no
// per-level intermediates. For every sampling point the four bilinear corner
// weights are folded with the attention weight into four scalars, then one
// fused axpy over the head's D contiguous channels adds them.
//
// Memory order matters more than arithmetic here. value [N, S, M, D] is first
// copied head-major to [N, M, S, D] (5 MB at SOFI's encoder size, ~3% of the
// op): one head's map is then a contiguous 640 KB slice that stays in L2 while
// all queries of that head are processed, where the original layout spreads it
// over 5 MB with a 1 KB stride that maps onto 1/8 of the cache sets. Measured
// at SOFI's sizes this is 1.3x (encoder, points near their query) to 1.9x
// (points anywhere) faster than sampling value in place, and no slower for the
// decoder, whose few samples per row hardly pay for the copy.
#include <cmath>
#include <cstring>

#include "msda.h"

namespace sofi_edge {
namespace {

// Rows of zeros stand in for corners outside the map, so the inner loop has no
// branch and stays vectorisable.
alignas(64) const float kZeros[kMaxHeadDim] = {};

struct Corners {
  const float* p[4];
  float w[4];
};

// grid_sample(bilinear, zeros, align_corners=False) at pixel coords (x, y),
// already shifted by -0.5. Returns false when all four corners are outside.
inline bool bilinear_corners(float x, float y, int64_t H, int64_t W, const float* level, int64_t stride,
                             float weight, Corners& c) {
  // Written as a negated conjunction so that NaN coordinates are skipped too.
  if (!(x > -1.f && y > -1.f && x < static_cast<float>(W) && y < static_cast<float>(H))) return false;
  const float xf = std::floor(x);
  const float yf = std::floor(y);
  const int64_t x0 = static_cast<int64_t>(xf);
  const int64_t y0 = static_cast<int64_t>(yf);
  const float fx = x - xf, fy = y - yf;
  const float gx = 1.f - fx, gy = 1.f - fy;
  // x < float(W) gives x0 <= W - 1 even where float(W) rounds above W (the float just below
  // float(W) is then below W), and likewise for y: x0 < W and y0 < H hold without a test.
  const bool x0in = x0 >= 0, x1in = x0 + 1 < W;
  const bool y0in = y0 >= 0, y1in = y0 + 1 < H;
  const int64_t at00 = (y0 * W + x0) * stride;  // offsets only; a pointer is formed for valid corners alone
  const int64_t right = stride, down = W * stride;
  c.p[0] = (y0in && x0in) ? level + at00 : kZeros;
  c.p[1] = (y0in && x1in) ? level + at00 + right : kZeros;
  c.p[2] = (y1in && x0in) ? level + at00 + down : kZeros;
  c.p[3] = (y1in && x1in) ? level + at00 + down + right : kZeros;
  c.w[0] = gy * gx * weight;
  c.w[1] = gy * fx * weight;
  c.w[2] = fy * gx * weight;
  c.w[3] = fy * fx * weight;
  return true;
}

// Head-major items: index j runs over (n, m, q) with q fastest, so a task
// stays on one head's slice; `item` is the (n, q, m) index of the inputs.
inline int64_t item_of(const MsdaDims& d, int64_t j) {
  const int64_t q = j % d.Lq;
  const int64_t nm = j / d.Lq;
  return ((nm / d.M) * d.Lq + q) * d.M + nm % d.M;
}

// DC > 0 fixes D at compile time (fully unrolled, accumulator in registers);
// DC == 0 handles any D, accumulating straight into the output row.
// Index bounds: validate.h has checked that N*S*M*D, N*Lq*M*L*P*2 and N*Lq*M*D fit (with
// room) in int64, and that every level satisfies start + H*W <= S; so every offset below
// (head slice, level start, corner, loc/attn row, output row) lies inside its tensor.
template <int DC>
__attribute__((always_inline)) inline void sample_item(const MsdaCpuJob& job, int64_t j) {
  const MsdaDims& d = job.dims;
  const int64_t D = DC > 0 ? DC : d.D;
  const int64_t item = item_of(d, j);
  const int64_t n = item / (d.Lq * d.M);
  const int64_t m = item % d.M;
  const float* value = job.value_head_major + (n * d.M + m) * d.S * D;  // [S, D] of this head
  const float* loc = job.t.sampling_locations + item * d.L * d.P * 2;
  const float* att = job.t.attention_weights + item * d.L * d.P;
  float* out = job.t.output + item * D;

  // The next queries of this head read loc/attn M items away, a stride the
  // hardware prefetcher does not follow.
  if (j + 2 < d.items() && (j + 2) % d.Lq >= 2) {
    const int64_t ahead = item + 2 * d.M;
    const char* pl = reinterpret_cast<const char*>(job.t.sampling_locations + ahead * d.L * d.P * 2);
    const char* pa = reinterpret_cast<const char*>(job.t.attention_weights + ahead * d.L * d.P);
    for (int64_t b = 0; b < d.L * d.P * 8; b += 64) __builtin_prefetch(pl + b);
    for (int64_t b = 0; b < d.L * d.P * 4; b += 64) __builtin_prefetch(pa + b);
  }

  float local[DC > 0 ? DC : 1];
  float* __restrict acc = DC > 0 ? local : out;
  for (int64_t k = 0; k < D; ++k) acc[k] = 0.f;

  for (int64_t l = 0; l < d.L; ++l) {
    const int64_t H = job.t.spatial_shapes[2 * l];
    const int64_t W = job.t.spatial_shapes[2 * l + 1];
    const float* level = value + job.t.level_start_index[l] * D;
    const float fW = static_cast<float>(W), fH = static_cast<float>(H);
    for (int64_t p = 0; p < d.P; ++p, loc += 2, ++att) {
      Corners c;
      if (!bilinear_corners(loc[0] * fW - 0.5f, loc[1] * fH - 0.5f, H, W, level, D, *att, c)) continue;
      const float* __restrict v0 = c.p[0];
      const float* __restrict v1 = c.p[1];
      const float* __restrict v2 = c.p[2];
      const float* __restrict v3 = c.p[3];
      const float w0 = c.w[0], w1 = c.w[1], w2 = c.w[2], w3 = c.w[3];
      for (int64_t k = 0; k < D; ++k) acc[k] += w0 * v0[k] + w1 * v1[k] + w2 * v2[k] + w3 * v3[k];
    }
  }
  if (DC > 0) std::memcpy(out, local, sizeof(float) * D);
}

}  // namespace

size_t MsdaCpuJob::num_tasks() const {
  return static_cast<size_t>((dims.items() + items_per_task - 1) / items_per_task);
}

size_t MsdaCpuJob::num_layout_tasks() const {
  return static_cast<size_t>((dims.N * dims.S + positions_per_task - 1) / positions_per_task);
}

void msda_cpu_layout_task(void* job_ptr, size_t task) {
  const MsdaCpuJob& job = *static_cast<const MsdaCpuJob*>(job_ptr);
  const MsdaDims& d = job.dims;
  const int64_t begin = static_cast<int64_t>(task) * job.positions_per_task;
  int64_t end = begin + job.positions_per_task;
  if (end > d.N * d.S) end = d.N * d.S;
  const size_t row = sizeof(float) * static_cast<size_t>(d.D);
  for (int64_t ns = begin; ns < end; ++ns) {
    const int64_t n = ns / d.S, s = ns % d.S;
    const float* src = job.t.value + ns * d.M * d.D;
    for (int64_t m = 0; m < d.M; ++m) std::memcpy(job.layout_buffer + ((n * d.M + m) * d.S + s) * d.D, src + m * d.D, row);
  }
}

// On x86-64 (GCC/clang with ifunc support) cloned for x86-64-v3 (AVX2 + FMA) with a
// baseline fallback: the binary stays portable (no -march=native) and picks the clone
// at load time. Elsewhere (Arm edge boxes) the compiler's baseline vectorisation is used.
#if defined(__x86_64__) && defined(__GNUC__) && defined(__linux__)
#define SOFI_EDGE_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define SOFI_EDGE_CLONES
#endif
SOFI_EDGE_CLONES
void msda_cpu_task(void* job_ptr, size_t task) {
  const MsdaCpuJob& job = *static_cast<const MsdaCpuJob*>(job_ptr);
  const int64_t begin = static_cast<int64_t>(task) * job.items_per_task;
  int64_t end = begin + job.items_per_task;
  if (end > job.dims.items()) end = job.dims.items();
  switch (job.dims.D) {
    case 32:
      for (int64_t j = begin; j < end; ++j) sample_item<32>(job, j);
      break;
    case 64:
      for (int64_t j = begin; j < end; ++j) sample_item<64>(job, j);
      break;
    case 16:
      for (int64_t j = begin; j < end; ++j) sample_item<16>(job, j);
      break;
    default:
      for (int64_t j = begin; j < end; ++j) sample_item<0>(job, j);
      break;
  }
}

}  // namespace sofi_edge
