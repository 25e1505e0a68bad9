// OpenVINO extension of <SOFI_EDGE_DOMAIN>::MSDeformAttn: an ov::op::Op whose
// CPU evaluate runs the same kernel as the onnxruntime op (cpu_run.h over
// kernel_cpu.cc), a conversion of the ONNX node of that domain into it, and the
// create_extensions entry point that ov::Core::add_extension(path) looks up.
//
// Built against the openvino wheel's own headers and libraries
// (openvino/include, openvino/libs), so it matches the OpenVINO that loads it.
#include <oneapi/tbb/blocked_range.h>
#include <oneapi/tbb/parallel_for.h>

#include <openvino/core/extension.hpp>
#include <openvino/core/op_extension.hpp>
#include <openvino/frontend/onnx/extension/conversion.hpp>
#include <openvino/op/constant.hpp>
#include <openvino/op/op.hpp>

#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "build_names.h"
#include "cpu_run.h"
#include "msda.h"
#include "validate.h"

namespace sofi_edge {
namespace {

constexpr size_t kInputs = 5;

std::vector<int64_t> shape_of(const ov::Tensor& t) {
  const ov::Shape s = t.get_shape();
  std::vector<int64_t> out;
  out.reserve(s.size());
  for (size_t v : s) {
    // No real tensor has such a dimension; refusing it keeps every later product in int64.
    if (v > static_cast<size_t>(std::numeric_limits<int64_t>::max())) OPENVINO_THROW("MSDeformAttn: dimension too large");
    out.push_back(static_cast<int64_t>(v));
  }
  return out;
}

// spatial_shapes / level_start_index as int64: the export writes i64, but
// OpenVINO's CPU plugin may have lowered integer tensors to i32.
std::vector<int64_t> int_table(const ov::Tensor& t, const char* name) {
  const size_t n = t.get_size();
  std::vector<int64_t> out(n);
  const ov::element::Type type = t.get_element_type();
  if (type == ov::element::i64) {
    const int64_t* p = t.data<const int64_t>();
    for (size_t i = 0; i < n; ++i) out[i] = p[i];
  } else if (type == ov::element::i32) {
    const int32_t* p = t.data<const int32_t>();
    for (size_t i = 0; i < n; ++i) out[i] = p[i];
  } else {
    OPENVINO_THROW("MSDeformAttn: ", name, " must be int64 (or int32), got ", type.get_type_name());
  }
  return out;
}

void require_f32(const ov::Tensor& t, const char* name) {
  if (t.get_element_type() != ov::element::f32) {
    OPENVINO_THROW("MSDeformAttn: ", name, " must be float32, got ", t.get_element_type().get_type_name());
  }
}

// TBB is OpenVINO's own thread pool: called from inside an inference, the loop
// runs in the arena of the calling stream, i.e. on its INFERENCE_NUM_THREADS.
void tbb_parallel_for(void (*fn)(void*, size_t), size_t tasks, void* job) {
  if (tasks <= 1) {
    for (size_t i = 0; i < tasks; ++i) fn(job, i);
    return;
  }
  oneapi::tbb::parallel_for(oneapi::tbb::blocked_range<size_t>(0, tasks), [&](const oneapi::tbb::blocked_range<size_t>& r) {
    for (size_t i = r.begin(); i != r.end(); ++i) fn(job, i);
  });
}

}  // namespace

class MSDeformAttn : public ov::op::Op {
 public:
  OPENVINO_OP(SOFI_EDGE_MSDA_OP, SOFI_EDGE_DOMAIN);

  MSDeformAttn() = default;
  explicit MSDeformAttn(const ov::OutputVector& inputs) : Op(inputs) { constructor_validate_and_infer_types(); }

  // Output [N, Lq, M * D] from value [N, S, M, D] and sampling_locations
  // [N, Lq, M, L, P, 2]; fully static shapes are checked as the kernel will.
  void validate_and_infer_types() override {
    NODE_VALIDATION_CHECK(this, get_input_size() == kInputs, "MSDeformAttn: takes 5 inputs, got ", get_input_size());
    const ov::element::Type type = get_input_element_type(0);
    NODE_VALIDATION_CHECK(this, type.is_dynamic() || type == ov::element::f32, "MSDeformAttn: value must be float32, got ",
                          type);
    // The level table is read as int64 below: a float one (1e30, NaN) would be converted out of range (UB).
    // int64 as exported, or i32 (the CPU plugin compiles the file's int64 constants as i32).
    for (size_t i : {size_t{1}, size_t{2}}) {
      const ov::element::Type t = get_input_element_type(i);
      NODE_VALIDATION_CHECK(this, t.is_dynamic() || t == ov::element::i64 || t == ov::element::i32, "MSDeformAttn: ",
                            i == 1 ? "spatial_shapes" : "level_start_index", " must be int64, got ", t);
    }
    const ov::PartialShape& value = get_input_partial_shape(0);
    const ov::PartialShape& loc = get_input_partial_shape(3);
    NODE_VALIDATION_CHECK(this, value.rank().compatible(4), "MSDeformAttn: value must be 4-D, got ", value);
    NODE_VALIDATION_CHECK(this, loc.rank().compatible(6), "MSDeformAttn: sampling_locations must be 6-D, got ", loc);
    bool all_static = true;
    for (size_t i = 0; i < kInputs; ++i) all_static = all_static && get_input_partial_shape(i).is_static();
    if (all_static) {
      std::vector<std::vector<int64_t>> s;
      for (size_t i = 0; i < kInputs; ++i) {
        const ov::Shape shape = get_input_shape(i);
        s.emplace_back(shape.begin(), shape.end());
      }
      MsdaDims dims;
      std::string err = msda_dims(s[0], s[1], s[2], s[3], s[4], dims);
      // An export bakes the level table in as constants: a crafted one is refused at compile time.
      const auto shapes = ov::as_type_ptr<ov::op::v0::Constant>(input_value(1).get_node_shared_ptr());
      const auto starts = ov::as_type_ptr<ov::op::v0::Constant>(input_value(2).get_node_shared_ptr());
      if (err.empty() && shapes && starts) {
        const std::vector<int64_t> table = shapes->cast_vector<int64_t>();
        const std::vector<int64_t> first = starts->cast_vector<int64_t>();
        if (table.size() == static_cast<size_t>(2 * dims.L) && first.size() == static_cast<size_t>(dims.L)) {
          err = msda_levels(dims, table.data(), first.data());
        }
      }
      NODE_VALIDATION_CHECK(this, err.empty(), err);
    }
    ov::PartialShape out = ov::PartialShape::dynamic(3);
    if (value.rank().is_static() && loc.rank().is_static()) {
      out = ov::PartialShape{loc[0], loc[1], value[2] * value[3]};
    }
    set_output_type(0, type.is_dynamic() ? ov::element::f32 : type, out);
  }

  std::shared_ptr<ov::Node> clone_with_new_inputs(const ov::OutputVector& new_args) const override {
    check_new_args_count(this, new_args);
    return std::make_shared<MSDeformAttn>(new_args);
  }

  bool visit_attributes(ov::AttributeVisitor&) override { return true; }  // the op has no attributes

  bool has_evaluate() const override { return true; }

  bool evaluate(ov::TensorVector& outputs, const ov::TensorVector& inputs) const override {
    OPENVINO_ASSERT(inputs.size() == kInputs && outputs.size() == 1, "MSDeformAttn: expected 5 inputs, 1 output");
    const ov::Tensor& value = inputs[0];
    const ov::Tensor& loc = inputs[3];
    const ov::Tensor& attn = inputs[4];
    require_f32(value, "value");
    require_f32(loc, "sampling_locations");
    require_f32(attn, "attention_weights");
    const std::vector<int64_t> shapes = int_table(inputs[1], "spatial_shapes");
    const std::vector<int64_t> starts = int_table(inputs[2], "level_start_index");

    // The same checks, in the same order, as the onnxruntime registration.
    MsdaDims dims;
    std::string err = msda_dims(shape_of(value), shape_of(inputs[1]), shape_of(inputs[2]), shape_of(loc),
                                shape_of(attn), dims);
    if (err.empty()) err = msda_levels(dims, shapes.data(), starts.data());
    if (!err.empty()) OPENVINO_THROW(err);

    ov::Tensor& output = outputs[0];
    output.set_shape(ov::Shape{static_cast<size_t>(dims.N), static_cast<size_t>(dims.Lq),
                               static_cast<size_t>(dims.M * dims.D)});
    if (dims.items() == 0 || dims.D == 0) return true;

    MsdaTensors t;
    t.value = value.data<const float>();
    t.spatial_shapes = shapes.data();
    t.level_start_index = starts.data();
    t.sampling_locations = loc.data<const float>();
    t.attention_weights = attn.data<const float>();
    t.output = output.data<float>();
    std::vector<float> layout;
    if (msda_needs_layout(dims)) {
      size_t floats = 0;
      if (!msda_layout_floats(dims, floats)) OPENVINO_THROW("MSDeformAttn: value's size overflows the address space");
      layout.resize(floats);
    }
    msda_cpu_run(dims, t, layout.empty() ? nullptr : layout.data(), tbb_parallel_for);
    return true;
  }
};

namespace {

ov::OutputVector convert_onnx_node(const ov::frontend::NodeContext& node) {
  const size_t n = node.get_input_size();
  if (n != kInputs) {
    // Worded "MSDeformAttn: …" as the op's own checks are, so the runtime names it as an invalid node.
    OPENVINO_THROW(SOFI_EDGE_MSDA_OP, ": the node must have 5 inputs (value, spatial_shapes, level_start_index, "
                   "sampling_locations, attention_weights), it has ", n);
  }
  ov::OutputVector inputs;
  for (size_t i = 0; i < n; ++i) inputs.push_back(node.get_input(static_cast<int>(i)));
  return std::make_shared<MSDeformAttn>(inputs)->outputs();
}

}  // namespace
}  // namespace sofi_edge

OPENVINO_CREATE_EXTENSIONS(std::vector<ov::Extension::Ptr>(
    {std::make_shared<ov::OpExtension<sofi_edge::MSDeformAttn>>(),
     std::make_shared<ov::frontend::onnx::ConversionExtension>(SOFI_EDGE_MSDA_OP, SOFI_EDGE_DOMAIN,
                                                               sofi_edge::convert_onnx_node)}));
