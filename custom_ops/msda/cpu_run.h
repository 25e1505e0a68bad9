// The whole CPU MSDeformAttn op over an engine's thread pool, shared by the
// onnxruntime registration (register.cc) and the OpenVINO extension
// (openvino_ext.cc): each supplies its own parallel-for and scratch memory,
// and both run exactly this sequence of passes over the same kernel.
#pragma once

#include <cstddef>
#include <cstdint>

#include "msda.h"

namespace sofi_edge {

// Work granularity of one thread-pool task: about 64k multiply-adds, small
// enough to balance two threads on the decoder's 515 queries, large enough to
// make the per-task dispatch negligible.
inline int64_t msda_items_per_task(const MsdaDims& d) {
  constexpr int64_t kWork = int64_t{1} << 16;
  const int64_t points = d.L * d.P;  // fits: msda_dims bounded items * L * P * 2
  if (points >= kWork) return 1;     // one item is already enough work (and L*P*D*4 might overflow)
  const int64_t per_item = points * (d.D > 0 ? d.D : 1) * 4;  // < 2^16 * kMaxHeadDim * 4
  const int64_t items = kWork / (per_item > 0 ? per_item : 1);
  return items > 0 ? items : 1;
}

// Whether the op needs the head-major copy of value (M > 1 and something to sample).
inline bool msda_needs_layout(const MsdaDims& d) { return d.M != 1 && d.S != 0; }

// Floats of that copy (N * M * S * D, value's own element count), into `floats`;
// false if the product does not fit in size_t (a shape no real tensor has,
// checked anyway so that a lying shape can never size a short buffer).
inline bool msda_layout_floats(const MsdaDims& d, size_t& floats) {
  const int64_t dims[4] = {d.N, d.S, d.M, d.D};
  size_t n = 1;
  for (int64_t v : dims) {
    if (v < 0 || __builtin_mul_overflow(n, static_cast<size_t>(v), &n)) return false;
  }
  if (__builtin_mul_overflow(n, sizeof(float), &floats)) return false;  // the byte count must fit too
  floats = n;
  return true;
}

// Runs the op on validated `dims` with inputs/output bound in `t`.
// `layout_buffer` holds msda_layout_floats(dims) floats when
// msda_needs_layout(dims), else may be null. `parallel_for(fn, tasks, job)`
// must call fn(job, i) once for every i in [0, tasks), in any order and on any
// threads, and return when all calls are done. Each task owns whole output
// rows, so the result does not depend on the thread count.
template <typename ParallelFor>
void msda_cpu_run(const MsdaDims& dims, const MsdaTensors& t, float* layout_buffer, ParallelFor&& parallel_for) {
  if (dims.items() == 0 || dims.D == 0) return;
  MsdaCpuJob job;
  job.dims = dims;
  job.t = t;
  job.items_per_task = msda_items_per_task(dims);
  job.positions_per_task = 256;
  if (msda_needs_layout(dims)) {
    job.layout_buffer = layout_buffer;
    job.value_head_major = layout_buffer;
    parallel_for(msda_cpu_layout_task, job.num_layout_tasks(), &job);
  } else {  // already head-major (M == 1), or nothing to sample
    job.value_head_major = t.value;
  }
  parallel_for(msda_cpu_task, job.num_tasks(), &job);
}

}  // namespace sofi_edge
