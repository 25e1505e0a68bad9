// onnxruntime registration of <SOFI_EDGE_DOMAIN>::MSDeformAttn (opset 1).
//
// The library links against no onnxruntime binary: RegisterCustomOps receives
// the API table from the runtime that loads it (SessionOptions
// .register_custom_ops_library). Built with SOFI_EDGE_WITH_CUDA it also
// registers the CUDA execution provider kernel from kernel_cuda.cu.
#define ORT_API_MANUAL_INIT
#include <onnxruntime_cxx_api.h>
#include <onnxruntime_lite_custom_op.h>
#undef ORT_API_MANUAL_INIT

#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "build_names.h"
#include "cpu_run.h"
#include "msda.h"
#include "validate.h"

namespace sofi_edge {
namespace {

using Ort::Custom::Tensor;

std::vector<int64_t> output_shape(const MsdaDims& d) { return {d.N, d.Lq, d.M * d.D}; }

// Scratch memory from the session's CPU allocator (an arena by default, so
// repeated runs reuse one block instead of faulting in fresh pages).
class Scratch {
 public:
  Scratch(OrtKernelContext* context, size_t bytes) {
    const Ort::MemoryInfo info = Ort::MemoryInfo::CreateCpu(OrtArenaAllocator, OrtMemTypeDefault);
    allocator_ = Ort::KernelContext(context).GetAllocator(*static_cast<const OrtMemoryInfo*>(info));
    // A constructor that throws runs no destructor: give the allocator back on every failure (it is a
    // heap object, and it holds a reference to the session's arena).
    try {
      data_ = allocator_->Alloc(allocator_, bytes);   // an arena that is full throws
    } catch (...) {
      release();
      throw;
    }
    if (data_ == nullptr) {
      release();
      ORT_CXX_API_THROW("MSDeformAttn: out of memory for the value layout buffer", ORT_FAIL);
    }
  }
  ~Scratch() {
    if (data_ != nullptr) allocator_->Free(allocator_, data_);
    release();
  }
  Scratch(const Scratch&) = delete;
  Scratch& operator=(const Scratch&) = delete;
  float* data() const { return static_cast<float*>(data_); }

 private:
  void release() {
    if (allocator_ != nullptr) Ort::GetApi().ReleaseAllocator(allocator_);
    allocator_ = nullptr;
  }
  OrtAllocator* allocator_ = nullptr;
  void* data_ = nullptr;
};

// Every input and output is required. The lite wrapper declares them optional, so onnxruntime
// accepted a node with an input left out ("") or no output, and the run then read a null tensor.
OrtCustomOpInputOutputCharacteristic required(const OrtCustomOp*, size_t) { return INPUT_OUTPUT_REQUIRED; }

Ort::Custom::OrtLiteCustomOp* all_required(Ort::Custom::OrtLiteCustomOp* op) {
  op->GetInputCharacteristic = required;
  op->GetOutputCharacteristic = required;
  return op;
}

// Shapes and the level table, checked alike for every provider (the CUDA op
// asks for the level table in CPU memory); empty when the inputs are valid.
std::string checked_dims(const Tensor<float>& value, const Tensor<int64_t>& spatial_shapes,
                         const Tensor<int64_t>& level_start_index, const Tensor<float>& sampling_locations,
                         const Tensor<float>& attention_weights, MsdaDims& dims) {
  std::string err = msda_dims(value.Shape(), spatial_shapes.Shape(), level_start_index.Shape(),
                              sampling_locations.Shape(), attention_weights.Shape(), dims);
  if (err.empty()) err = msda_levels(dims, spatial_shapes.Data(), level_start_index.Data());
  return err;
}

void bind_inputs(MsdaTensors& t, const Tensor<float>& value, const Tensor<int64_t>& spatial_shapes,
                 const Tensor<int64_t>& level_start_index, const Tensor<float>& sampling_locations,
                 const Tensor<float>& attention_weights) {
  t.value = value.Data();
  t.spatial_shapes = spatial_shapes.Data();
  t.level_start_index = level_start_index.Data();
  t.sampling_locations = sampling_locations.Data();
  t.attention_weights = attention_weights.Data();
}

Ort::Status compute_cpu_impl(OrtKernelContext* context, const Tensor<float>& value,
                             const Tensor<int64_t>& spatial_shapes, const Tensor<int64_t>& level_start_index,
                             const Tensor<float>& sampling_locations, const Tensor<float>& attention_weights,
                             Tensor<float>& output) {
  MsdaDims dims;
  const std::string err =
      checked_dims(value, spatial_shapes, level_start_index, sampling_locations, attention_weights, dims);
  if (!err.empty()) return Ort::Status(err.c_str(), ORT_INVALID_ARGUMENT);

  MsdaTensors t;
  t.output = output.Allocate(output_shape(dims));
  if (dims.items() == 0 || dims.D == 0) return Ort::Status(nullptr);
  bind_inputs(t, value, spatial_shapes, level_start_index, sampling_locations, attention_weights);
  std::unique_ptr<Scratch> scratch;
  if (msda_needs_layout(dims)) {
    size_t floats = 0;
    if (!msda_layout_floats(dims, floats)) {
      return Ort::Status("MSDeformAttn: value's size overflows the address space", ORT_INVALID_ARGUMENT);
    }
    scratch = std::make_unique<Scratch>(context, sizeof(float) * floats);
  }
  // ORT's intra-op pool (runs inline when intra_op_num_threads == 1).
  Ort::KernelContext ctx(context);
  msda_cpu_run(dims, t, scratch ? scratch->data() : nullptr,
               [&ctx](void (*fn)(void*, size_t), size_t tasks, void* job) { ctx.ParallelFor(fn, tasks, 0, job); });
  return Ort::Status(nullptr);
}

#ifdef SOFI_EDGE_WITH_CUDA
Ort::Status compute_cuda_impl(OrtKernelContext* context, const Tensor<float>& value,
                              const Tensor<int64_t>& spatial_shapes, const Tensor<int64_t>& level_start_index,
                              const Tensor<float>& sampling_locations, const Tensor<float>& attention_weights,
                              Tensor<float>& output) {
  MsdaDims dims;
  std::string err =
      checked_dims(value, spatial_shapes, level_start_index, sampling_locations, attention_weights, dims);
  if (err.empty() && dims.L > kMaxCudaLevels) {
    err = "MSDeformAttn (CUDA): at most " + std::to_string(kMaxCudaLevels) + " levels are supported, got " +
          std::to_string(dims.L);
  }
  if (!err.empty()) return Ort::Status(err.c_str(), ORT_INVALID_ARGUMENT);

  MsdaTensors t;
  t.output = output.Allocate(output_shape(dims));
  if (dims.items() == 0 || dims.D == 0) return Ort::Status(nullptr);
  bind_inputs(t, value, spatial_shapes, level_start_index, sampling_locations, attention_weights);
  void* stream = Ort::KernelContext(context).GetGPUComputeStream();
  const int rc = msda_cuda_launch(dims, t, stream);
  if (rc != 0) {
    const std::string msg = "MSDeformAttn (CUDA): kernel launch failed with cudaError " + std::to_string(rc);
    return Ort::Status(msg.c_str(), ORT_RUNTIME_EXCEPTION);
  }
  return Ort::Status(nullptr);
}
#endif

// Exceptions must not cross into onnxruntime: they become statuses here.
template <typename Fn>
Ort::Status guarded(Fn&& fn) {
  try {
    return fn();
  } catch (const Ort::Exception& e) {
    return Ort::Status(e);
  } catch (const std::exception& e) {
    return Ort::Status(e);
  }
}

Ort::Status compute_cpu(OrtKernelContext* context, const Tensor<float>& value, const Tensor<int64_t>& spatial_shapes,
                        const Tensor<int64_t>& level_start_index, const Tensor<float>& sampling_locations,
                        const Tensor<float>& attention_weights, Tensor<float>& output) {
  return guarded([&] {
    return compute_cpu_impl(context, value, spatial_shapes, level_start_index, sampling_locations, attention_weights,
                            output);
  });
}

#ifdef SOFI_EDGE_WITH_CUDA
Ort::Status compute_cuda(OrtKernelContext* context, const Tensor<float>& value, const Tensor<int64_t>& spatial_shapes,
                         const Tensor<int64_t>& level_start_index, const Tensor<float>& sampling_locations,
                         const Tensor<float>& attention_weights, Tensor<float>& output) {
  return guarded([&] {
    return compute_cuda_impl(context, value, spatial_shapes, level_start_index, sampling_locations, attention_weights,
                             output);
  });
}
#endif

// Output [N, Lq, M * D] from value [N, S, M, D] and sampling_locations
// [N, Lq, M, L, P, 2]; symbolic N and Lq are passed through.
Ort::Status infer_shape(Ort::ShapeInferContext& ctx) {
  using Dim = Ort::ShapeInferContext::SymbolicInteger;
  // A crafted node may list fewer inputs than the op has. ORT only logs a
  // returned status here, but fails the model load on an exception.
  if (ctx.GetInputCount() != 5) {
    std::string msg = "MSDeformAttn: the node must have 5 inputs (value, spatial_shapes, level_start_index, "
                            "sampling_locations, attention_weights), it has " + std::to_string(ctx.GetInputCount());
    ORT_CXX_API_THROW(std::move(msg), ORT_INVALID_GRAPH);
  }
  const auto& value = ctx.GetInputShape(0);
  const auto& loc = ctx.GetInputShape(3);
  if (value.size() != 4 || loc.size() != 6) {
    return Ort::Status("MSDeformAttn: value must be 4-D and sampling_locations 6-D", ORT_INVALID_ARGUMENT);
  }
  const bool channels_known = value[2].IsInt() && value[3].IsInt() && value[2].AsInt() >= 0 && value[3].AsInt() >= 0;
  // ORT writes integer dims verbatim, so an unknown M * D has no integer to
  // give; the output then keeps the type alone.
  if (!channels_known) return Ort::Status(nullptr);
  int64_t channels = 0;  // M and D are the graph's declared dims: a crafted file may make M * D overflow
  if (!checked_mul(value[2].AsInt(), value[3].AsInt(), channels)) {
    return Ort::Status("MSDeformAttn: value's declared M * D is too large", ORT_INVALID_ARGUMENT);
  }
  return ctx.SetOutputShape(0, {loc[0], loc[1], Dim(channels)});
}

Ort::Custom::OrtLiteCustomOp* cpu_op() {
  static std::unique_ptr<Ort::Custom::OrtLiteCustomOp> op{all_required(
      Ort::Custom::CreateLiteCustomOp(SOFI_EDGE_MSDA_OP, "CPUExecutionProvider", compute_cpu, infer_shape))};
  return op.get();
}

#ifdef SOFI_EDGE_WITH_CUDA
Ort::Custom::OrtLiteCustomOp* cuda_op() {
  static std::unique_ptr<Ort::Custom::OrtLiteCustomOp> op{[] {
    auto* created = Ort::Custom::CreateLiteCustomOp(SOFI_EDGE_MSDA_OP, "CUDAExecutionProvider", compute_cuda,
                                                    infer_shape);
    // spatial_shapes and level_start_index (inputs 1, 2) are tiny tables the
    // host needs for validation and the launch: ask ORT to keep them on CPU.
    created->GetInputMemoryType = [](const OrtCustomOp*, size_t index) {
      return (index == 1 || index == 2) ? OrtMemTypeCPUInput : OrtMemTypeDefault;
    };
    return all_required(created);
  }()};
  return op.get();
}
#endif

}  // namespace
}  // namespace sofi_edge

extern "C" __attribute__((visibility("default"))) OrtStatus* ORT_API_CALL
RegisterCustomOps(OrtSessionOptions* options, const OrtApiBase* api_base) {
  const OrtApi* api = api_base->GetApi(ORT_API_VERSION);
  if (api == nullptr) {
    // Version 1 of the table always exists and has CreateStatus.
    const std::string msg = std::string("sofi-edge MSDeformAttn library needs onnxruntime API version ") +
                            std::to_string(ORT_API_VERSION) + " or newer, the runtime is " +
                            api_base->GetVersionString() + "; upgrade onnxruntime";
    return api_base->GetApi(1)->CreateStatus(ORT_FAIL, msg.c_str());
  }
  // The domain must outlive every session created from these options: one, made at the first
  // registration and kept for the library's lifetime (onnxruntime stores only its pointer, so every
  // registration shares it; one per registration grew without bound in a service that opens
  // sessions per request).
  static std::unique_ptr<Ort::CustomOpDomain> domain;
  static std::mutex mutex;
  try {
    std::lock_guard<std::mutex> lock(mutex);
    Ort::InitApi(api);
    if (!domain) {
      auto made = std::make_unique<Ort::CustomOpDomain>(SOFI_EDGE_DOMAIN);
      made->Add(sofi_edge::cpu_op());
#ifdef SOFI_EDGE_WITH_CUDA
      made->Add(sofi_edge::cuda_op());
#endif
      domain = std::move(made);
    }
    Ort::UnownedSessionOptions(options).Add(*domain);
  } catch (const Ort::Exception& e) {
    return api->CreateStatus(e.GetOrtErrorCode(), e.what());
  } catch (const std::exception& e) {
    return api->CreateStatus(ORT_FAIL, e.what());
  }
  return nullptr;
}
