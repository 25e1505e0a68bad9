// Shape checks shared by the CPU and CUDA registrations. They return an empty
// string when the inputs are consistent, else a message naming the bad input.
//
// The shapes and the level table come from the model file, which may be
// crafted: no product or sum of two sizes is formed before it is known to fit
// (checked multiplication, division-based bounds), so every index the kernels
// compute afterwards is bounded by an element count that fits with room to spare.
#pragma once

#include <cstdint>
#include <initializer_list>
#include <sstream>
#include <string>
#include <vector>

#include "msda.h"

namespace sofi_edge {

// Largest element count of any tensor or buffer the op touches. An eighth of
// INT64_MAX: byte counts (x4) and the CUDA grid-stride step still fit in int64.
constexpr int64_t kMaxElements = INT64_MAX / 8;

// a * b into `out`; false when an operand is negative or the product exceeds kMaxElements.
inline bool checked_mul(int64_t a, int64_t b, int64_t& out) {
  if (a < 0 || b < 0) return false;
  int64_t r = 0;
  if (__builtin_mul_overflow(a, b, &r) || r > kMaxElements) return false;
  out = r;
  return true;
}

// Product of `factors` with the same rule as checked_mul.
inline bool checked_product(std::initializer_list<int64_t> factors, int64_t& out) {
  int64_t r = 1;
  for (const int64_t f : factors) {
    if (!checked_mul(r, f, r)) return false;
  }
  out = r;
  return true;
}

inline std::string shape_str(const std::vector<int64_t>& s) {
  std::ostringstream o;
  o << "[";
  for (size_t i = 0; i < s.size(); ++i) o << (i ? ", " : "") << s[i];
  o << "]";
  return o.str();
}

// Derives the problem size from the five input shapes.
inline std::string msda_dims(const std::vector<int64_t>& value, const std::vector<int64_t>& shapes,
                             const std::vector<int64_t>& starts, const std::vector<int64_t>& loc,
                             const std::vector<int64_t>& attn, MsdaDims& d) {
  std::ostringstream err;
  bool negative = false;
  for (const auto* s : {&value, &shapes, &starts, &loc, &attn}) {
    for (const int64_t v : *s) negative = negative || v < 0;
  }
  int64_t items = 0, scratch = 0;
  if (value.size() != 4) {
    err << "value must be [N, S, M, D], got " << shape_str(value);
  } else if (shapes.size() != 2 || shapes[1] != 2) {
    err << "spatial_shapes must be [L, 2], got " << shape_str(shapes);
  } else if (starts.size() != 1 || starts[0] != shapes[0]) {
    err << "level_start_index must be [L] with L = " << shapes[0] << ", got " << shape_str(starts);
  } else if (loc.size() != 6 || loc[5] != 2) {
    err << "sampling_locations must be [N, Lq, M, L, P, 2], got " << shape_str(loc);
  } else if (attn.size() != 5) {
    err << "attention_weights must be [N, Lq, M, L, P], got " << shape_str(attn);
  } else if (negative) {
    err << "negative dimension in value " << shape_str(value) << ", spatial_shapes " << shape_str(shapes)
        << ", sampling_locations " << shape_str(loc) << " or attention_weights " << shape_str(attn);
  } else if (loc[0] != value[0] || loc[2] != value[2] || loc[3] != shapes[0]) {
    err << "sampling_locations " << shape_str(loc) << " does not match value " << shape_str(value)
        << " and spatial_shapes " << shape_str(shapes) << " in N, M or L";
  } else if (attn[0] != loc[0] || attn[1] != loc[1] || attn[2] != loc[2] || attn[3] != loc[3] ||
             attn[4] != loc[4]) {
    err << "attention_weights " << shape_str(attn) << " must equal sampling_locations " << shape_str(loc)
        << " without its last axis";
  } else if (value[3] > kMaxHeadDim) {
    err << "channels per head D = " << value[3] << " exceeds the supported " << kMaxHeadDim;
  } else if (!checked_product({value[0], value[1], value[2], value[3]}, scratch) ||
             !checked_product({loc[0], loc[1], loc[2]}, items) ||
             !checked_product({items, loc[3], loc[4], 2}, scratch) ||
             !checked_product({items, value[3]}, scratch) || !checked_product({value[2], value[3]}, scratch)) {
    // Tensors ORT allocated cannot be this large, but a zero-sized axis lets
    // the others be anything; the output [N, Lq, M*D] would then overflow.
    err << "sizes too large: value " << shape_str(value) << " with sampling_locations " << shape_str(loc)
        << " needs more than " << kMaxElements << " elements";
  }
  if (!err.str().empty()) return "MSDeformAttn: " + err.str();
  d.N = value[0];
  d.S = value[1];
  d.M = value[2];
  d.D = value[3];
  d.Lq = loc[1];
  d.L = loc[3];
  d.P = loc[4];
  return {};
}

// Host-side check of the level table: every level must lie inside value's S
// axis, i.e. 0 <= start and H * W <= S - start, tested without forming H * W
// or start + H * W (either may overflow for crafted tables).
inline std::string msda_levels(const MsdaDims& d, const int64_t* shapes, const int64_t* starts) {
  for (int64_t l = 0; l < d.L; ++l) {
    const int64_t H = shapes[2 * l], W = shapes[2 * l + 1], s = starts[l];
    const bool fits = H >= 0 && W >= 0 && s >= 0 && s <= d.S && (H == 0 || W <= (d.S - s) / H);
    if (!fits) {
      std::ostringstream err;
      err << "MSDeformAttn: level " << l << " (H=" << H << ", W=" << W << ", start=" << s
          << ") does not fit in value's S = " << d.S
          << "; spatial_shapes and level_start_index must describe value's flattened levels";
      return err.str();
    }
  }
  return {};
}

}  // namespace sofi_edge
