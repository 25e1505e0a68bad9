// CUDA kernel of MSDeformAttn, same semantics as kernel_cpu.cc
// (grid_sample bilinear, zeros, align_corners=False).
//
// One thread per output element (n, q, m, d): for D = 32 a warp is one head,
// so each corner read `value[n, s, m, 0:D]` is one coalesced 128-byte load and
// the per-point locations and weights are broadcast within the warp.
#include <cuda_runtime.h>

#include <cstdint>

#include "msda.h"

namespace sofi_edge {
namespace {

struct LevelTable {
  int64_t h[kMaxCudaLevels];
  int64_t w[kMaxCudaLevels];
  int64_t start[kMaxCudaLevels];
};

__device__ __forceinline__ float corner(const float* __restrict__ level, int64_t y, int64_t x, int64_t H, int64_t W,
                                        int64_t stride) {
  return (y >= 0 && y < H && x >= 0 && x < W) ? __ldg(level + (y * W + x) * stride) : 0.f;
}

__global__ void msda_kernel(const float* __restrict__ value, const float* __restrict__ loc,
                            const float* __restrict__ attn, float* __restrict__ out, MsdaDims d, LevelTable lv) {
  const int64_t total = d.items() * d.D;
  const int64_t stride = d.M * d.D;
  for (int64_t idx = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x; idx < total;
       idx += static_cast<int64_t>(gridDim.x) * blockDim.x) {
    const int64_t c = idx % d.D;
    const int64_t item = idx / d.D;
    const int64_t n = item / (d.Lq * d.M);
    const int64_t m = item % d.M;
    const float* v = value + n * d.S * stride + m * d.D + c;
    const float* l_ptr = loc + item * d.L * d.P * 2;
    const float* a_ptr = attn + item * d.L * d.P;
    float acc = 0.f;
    for (int64_t l = 0; l < d.L; ++l) {
      const int64_t H = lv.h[l], W = lv.w[l];
      const float* level = v + lv.start[l] * stride;
      for (int64_t p = 0; p < d.P; ++p, l_ptr += 2, ++a_ptr) {
        const float x = __ldg(l_ptr) * static_cast<float>(W) - 0.5f;
        const float y = __ldg(l_ptr + 1) * static_cast<float>(H) - 0.5f;
        if (!(x > -1.f && y > -1.f && x < static_cast<float>(W) && y < static_cast<float>(H))) continue;
        const float xf = floorf(x), yf = floorf(y);
        const int64_t x0 = static_cast<int64_t>(xf), y0 = static_cast<int64_t>(yf);
        const float fx = x - xf, fy = y - yf, gx = 1.f - fx, gy = 1.f - fy;
        const float s = gy * gx * corner(level, y0, x0, H, W, stride) + gy * fx * corner(level, y0, x0 + 1, H, W, stride) +
                        fy * gx * corner(level, y0 + 1, x0, H, W, stride) +
                        fy * fx * corner(level, y0 + 1, x0 + 1, H, W, stride);
        acc += __ldg(a_ptr) * s;
      }
    }
    out[idx] = acc;
  }
}

}  // namespace

int msda_cuda_launch(const MsdaDims& dims, const MsdaTensors& t, void* stream) {
  LevelTable lv{};
  for (int64_t l = 0; l < dims.L; ++l) {
    lv.h[l] = t.spatial_shapes[2 * l];
    lv.w[l] = t.spatial_shapes[2 * l + 1];
    lv.start[l] = t.level_start_index[l];
  }
  // items * D <= kMaxElements (validate.h): the block count and the kernel's
  // grid-stride index (total + gridDim * blockDim) cannot overflow.
  const int64_t total = dims.items() * dims.D;
  constexpr int threads = 256;
  int64_t blocks = (total + threads - 1) / threads;
  if (blocks > 65535 * 8) blocks = 65535 * 8;  // the grid-stride loop covers the rest
  msda_kernel<<<static_cast<unsigned>(blocks), threads, 0, static_cast<cudaStream_t>(stream)>>>(
      t.value, t.sampling_locations, t.attention_weights, t.output, dims, lv);
  return static_cast<int>(cudaGetLastError());
}

}  // namespace sofi_edge
