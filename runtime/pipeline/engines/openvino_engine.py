"""The OpenVINO engine: the exported ``.onnx`` read directly, compiled for the CPU.

OpenVINO is an optional extra (``pip install 'sofi-edge[openvino]'``); nothing here is
imported unless this engine is asked for. SOFI's custom-op export needs the
``msda_openvino`` extension (``python -m custom_ops.build``), which runs the same
MSDeformAttn kernel as the onnxruntime op.
"""
from __future__ import annotations

import functools
import re
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.errors import (CustomOpLibraryError, EngineError, ModelLoadError, ModelRunError,
                            PrecisionError, ProviderError, SofiEdgeError)
from runtime.pipeline.metadata import ModelSpec, check_unique_keys, not_utf8_error, not_utf8_names_error
from runtime.pipeline.session import CPU, library_path, model_file_problem, provider_names

NAME = "openvino"
EXTRA = "pip install 'sofi-edge[openvino]'"
DEVICE = "CPU"
PRECISIONS: tuple[str, ...] = ("f32", "bf16")
EXTENSION_LIB = "msda_openvino"
EXTENSION_BUILD = "python -m custom_ops.build msda_openvino"


# OpenVINO prefixes its messages with where in its sources they were raised ("Exception from
# src/inference/src/cpp/core.cpp:84:", "Check 'false' failed at src/frontends/...:47:"): the cause follows.
_SOURCE_LINE = re.compile(r"^(?:Exception from \S+:\d+:?|Check '.*' failed at \S+:\d+:?)$")
MAX_REASON = 400


def reason(exc: BaseException) -> str:
    """OpenVINO's message for ``exc`` on one line, without its source locations."""
    lines = [" ".join(line.split()) for line in str(exc).splitlines()]
    kept = [line for line in lines if line and not _SOURCE_LINE.match(line)]
    text = "; ".join(kept) or type(exc).__name__
    return text if len(text) <= MAX_REASON else text[:MAX_REASON - 1] + "…"


def openvino_module():
    """The ``openvino`` package, or EngineError saying which extra installs it."""
    try:
        import openvino
    except ImportError as exc:
        raise EngineError(f"the OpenVINO engine needs the openvino package, which is not installed ({exc}); "
                          f"install the extra with `{EXTRA}`, or use --engine onnxruntime.") from None
    except OSError as exc:             # installed, but a shared library of it does not load
        raise EngineError(f"the openvino package is installed but does not load ({exc}); reinstall it with "
                          f"`{EXTRA}`, or use --engine onnxruntime.") from None
    return openvino


def extension_path() -> Path | None:
    """The built OpenVINO MSDeformAttn extension, or None where it is not built (or custom_ops is absent)."""
    try:
        from custom_ops.paths import library_file
    except ImportError:
        return None
    path = library_file(EXTENSION_LIB)
    return path if path.is_file() else None


@functools.lru_cache(maxsize=4)
def _core(extension: str | None):
    """One ``ov.Core`` per extension file: an extension is added to a core once, for the process."""
    ov = openvino_module()
    core = ov.Core()
    if extension is not None:
        try:
            core.add_extension(extension)
        except Exception as exc:        # OpenVINO raises RuntimeError subclasses of its own
            raise CustomOpLibraryError(f"OpenVINO cannot load the MSDeformAttn extension {extension}: {reason(exc)}. "
                                       f"Rebuild it with `{EXTENSION_BUILD}`.") from exc
    return core


def is_onnx(path: Path) -> bool:
    """Whether OpenVINO's ONNX reader takes the file. ``Core.read_model`` tries every reader it has (IR, TF,
    TFLite, Paddle): an IR saved as ``m.onnx`` ran, reading a ``m.bin`` beside it that may be a FIFO (a hang)
    or a link out of the folder, and a text file went through TensorFlow's parser."""
    from openvino.frontend import FrontEndManager

    try:
        return bool(FrontEndManager().load_by_framework("onnx").supported(str(path)))
    except Exception:                   # OpenVINO raises RuntimeError subclasses of its own
        return False


def cpu_precisions() -> tuple[str, ...]:
    """Inference precisions this CPU runs natively under OpenVINO ("bf16" needs AVX512_BF16 or AMX)."""
    caps = _core(None).get_property(DEVICE, "OPTIMIZATION_CAPABILITIES")
    return tuple(p for p, cap in (("f32", "FP32"), ("bf16", "BF16")) if cap in caps)


def _spec_of(model, path: Path) -> ModelSpec:
    """The sofi-edge metadata of the ONNX file, which OpenVINO keeps under rt_info['framework']."""
    props: dict[str, str] = {}
    if model.has_rt_info(["framework"]):
        try:
            framework = model.get_rt_info(["framework"]).astype(dict)
            props = {str(k): v.astype(str) if hasattr(v, "astype") else str(v) for k, v in framework.items()}
        except UnicodeDecodeError as exc:              # a key or value that is not UTF-8, anyone's
            raise not_utf8_error(path, exc) from None
    return ModelSpec.from_props(props, source=str(path))


def _precision_of(compiled) -> str:
    """The precision the compiled model really infers at ("f32", "bf16", ...)."""
    hint = compiled.get_property("INFERENCE_PRECISION_HINT")
    return {"float32": "f32", "f32": "f32", "bfloat16": "bf16", "bf16": "bf16",
            "float16": "f16", "f16": "f16"}.get(str(getattr(hint, "type_name", hint)).lower(), str(hint))


MAX_STATIC_BATCHES = 3            # batch sizes compiled statically per engine (each holds its own buffers:
                                  # SOFI +0.4 GB at batch 2); further ones share the dynamic graph


def _static_batch(model) -> int | None:
    """The graph's fixed batch size, or None when its first input's batch axis is dynamic."""
    shape = model.inputs[0].get_partial_shape() if model.inputs else None
    if shape is None or shape.rank.is_dynamic or shape.rank.get_length() == 0:
        return None                    # refused by ModelSpec.check_graph's caller (check_batch_axis)
    dim = shape[0]
    return dim.get_length() if dim.is_static else None


_NUMPY_NAMES = {"f16": "float16", "f32": "float32", "f64": "float64", "i8": "int8", "i16": "int16", "i32": "int32",
                "i64": "int64", "u8": "uint8", "u16": "uint16", "u32": "uint32", "u64": "uint64", "boolean": "bool"}


def _numpy_type(port) -> str:
    """A port's element type as numpy names it ("float32" for OpenVINO's f32); OpenVINO's own name where
    numpy has no such type ("bf16", "f8e4m3", "u4": ``to_dtype`` maps them to float16, uint8, int8)."""
    name = port.get_element_type().get_type_name()
    return _NUMPY_NAMES.get(name, name)


def _ov_shape(port) -> tuple | None:
    """A port's shape with None for each dynamic axis; None when its rank is unknown."""
    shape = port.get_partial_shape()
    if shape.rank.is_dynamic:
        return None
    return tuple(d.get_length() if d.is_static else None for d in shape)


def _invalid_msda(path: Path, text: str) -> ModelLoadError | None:
    """The error for an MSDeformAttn node that the extension's own checks refused (e.g. a crafted level
    table), from OpenVINO's message ``text``; None when the message is about something else."""
    if f"{C.MSDA_OP}: " not in text:
        return None
    why = text[text.index(f"{C.MSDA_OP}: "):].splitlines()[0].strip()
    return ModelLoadError(f"{path}: its {C.MSDA_OP} node is invalid ({why}); the file is malformed or was not "
                          "written by `sofi-edge export`: re-export it.")


def _with_batch(model, batch: int, path: Path):
    """A copy of ``model`` with every input's batch axis fixed to ``batch`` (the other axes as declared)."""
    static = model.clone()
    try:
        shapes = {}
        for port in static.inputs:
            shape = port.get_partial_shape()
            shape[0] = batch
            shapes[port] = shape
        static.reshape(shapes)
    except Exception as exc:           # a graph whose shapes do not follow the batch axis
        raise _invalid_msda(path, str(exc)) or ModelLoadError(
            f"OpenVINO cannot fix the batch of {path} to {batch}: {reason(exc)}") from None
    return static


def _compile(core, model, config: dict, path: Path):
    try:
        return core.compile_model(model, DEVICE, config)
    except Exception as exc:
        raise ModelLoadError(f"OpenVINO cannot compile {path} for the {DEVICE}: {reason(exc)}") from exc


def _port_name(port, declared: tuple[str, ...]) -> str:
    """The graph's own name of a port. A tensor OpenVINO merged through an Identity has several names
    (e.g. {"h", "pred_hline_logits"}) and ``get_any_name`` may return either: prefer the declared one."""
    names = port.get_names()
    for name in declared:
        if name in names:
            return name
    return port.get_any_name()


@dataclass
class _Variant:
    """One compiled form of the model: its infer request and its outputs' names, in port order."""

    compiled: object
    request: object
    outputs: list[str]


class OpenVINOEngine:
    """A model compiled by OpenVINO for the CPU, latency hint, ``threads`` inference threads."""

    name = NAME

    def __init__(self, path: Path, model, core, config: dict, spec: ModelSpec, threads: int | None) -> None:
        """Compiles ``model`` for batch 1 (or for the file's own fixed batch) right away."""
        self.path, self.spec, self.threads = path, spec, threads
        self.providers = [f"{NAME}:{DEVICE}"]
        self._ov = openvino_module()
        self._model, self._core, self._config = model, core, config
        # Compiled variants by batch size (None: the dynamic-batch graph), the one used last at the end.
        # Not thread-safe: each variant has one infer request (as the engine always had).
        self._by_batch: OrderedDict[int | None, _Variant] = OrderedDict()
        self._refused: set[int] = set()                # sizes OpenVINO would not compile statically
        self._inputs = [_port_name(p, spec.inputs) for p in model.inputs]
        first = self._for_batch(_static_batch(model) or 1)
        self._outputs = first.outputs
        self.precision = _precision_of(first.compiled)

    @property
    def compiled(self):
        """The compiled model used last (the batch-1 one after opening a dynamic-batch file)."""
        return next(reversed(self._by_batch.values())).compiled

    def _keep(self, batch: int | None, compiled) -> "_Variant":
        try:
            request = compiled.create_infer_request()
        except Exception as exc:       # e.g. the buffers of a large batch do not fit in memory
            raise EngineError(f"OpenVINO cannot prepare {self.path} for batch {batch}: {reason(exc)}") from exc
        variant = _Variant(compiled, request, [_port_name(p, self.spec.outputs) for p in compiled.outputs])
        self._by_batch[batch] = variant
        return variant

    def _for_batch(self, batch: int) -> "_Variant":
        """The compiled variant for ``batch`` rows, compiling it on first use: a model compiled for that
        static batch (OpenVINO's CPU plugin fuses and tiles better with static shapes: SOFI 1.17× at
        batch 1, docs/engines.md), the file's own graph where its batch is fixed, or the dynamic-batch
        graph for sizes beyond the first ``MAX_STATIC_BATCHES`` and for a size whose static copy
        OpenVINO refused. A graph that does not compile at all is a ModelLoadError."""
        if batch in self._by_batch:
            self._by_batch.move_to_end(batch)
            return self._by_batch[batch]
        fixed = _static_batch(self._model)
        if fixed is not None:                          # a fixed-batch graph: only ever one compiled model
            if self._by_batch:                         # (another batch size: OpenVINO names the mismatch)
                return next(reversed(self._by_batch.values()))
            return self._keep(fixed, _compile(self._core, self._model, self._config, self.path))
        statics = sum(1 for k in self._by_batch if k is not None)
        if statics < MAX_STATIC_BATCHES and batch not in self._refused:
            try:
                return self._keep(batch, _compile(self._core, _with_batch(self._model, batch, self.path),
                                                  self._config, self.path))
            except SofiEdgeError as exc:
                if "node is invalid" in str(exc) and C.MSDA_OP in str(exc):
                    raise                       # the op's own checks refused its level table: for any batch
                self._refused.add(batch)
        # Many batch sizes (each static compile costs about a second), or this size's static copy refused.
        if None in self._by_batch:
            self._by_batch.move_to_end(None)
            return self._by_batch[None]
        return self._keep(None, _compile(self._core, self._model, self._config, self.path))

    @classmethod
    def open(cls, model_path: str | Path, providers=None, threads: int | None = None,
             custom_ops: str | Path | None = "auto", precision: str = "f32") -> "OpenVINOEngine":
        """Read and compile ``model_path``. ``custom_ops``: "auto" adds the built extension when there is
        one, a path adds that file, None adds nothing. ``precision``: "f32" or "bf16" (refused where the
        CPU cannot run it, never silently run as f32)."""
        path = Path(model_path)
        if why := model_file_problem(path):
            raise ModelLoadError(why)
        # A CPU-only list of names; one that gives onnxruntime options names onnxruntime (auto keeps it there).
        cpu_list = (isinstance(providers, (list, tuple)) and providers and set(provider_names(providers)) == {CPU}
                    and not any(isinstance(p, tuple) and p[1] for p in providers))
        if providers not in (None, "auto", "cpu") and not cpu_list:
            raise ProviderError(f"the OpenVINO engine runs on the CPU only, without onnxruntime's provider options, "
                                f"not provider {providers!r}; use --engine onnxruntime for those (and for CUDA).")
        if precision not in PRECISIONS:
            raise PrecisionError(f"unknown precision {precision!r} for OpenVINO; choose one of {PRECISIONS}.")
        openvino_module()
        if precision not in cpu_precisions():
            raise PrecisionError(f"this CPU has no native {precision} support in OpenVINO (it lacks AVX512_BF16/AMX; "
                                 f"OpenVINO reports {', '.join(cpu_precisions())}); use precision 'f32'.")
        extension = extension_path() if custom_ops == "auto" else (library_path(custom_ops) if custom_ops else None)
        core = _core(None if extension is None else str(extension))
        if not is_onnx(path):
            raise ModelLoadError(f"OpenVINO cannot read {path}: it is not an ONNX model (this engine reads only ONNX "
                                 "files, not OpenVINO's other formats). Check that it was written by `sofi-edge export`.")
        try:
            model = core.read_model(str(path))
        except Exception as exc:
            text = str(exc)
            if extension is not None and (invalid := _invalid_msda(path, text)):
                raise invalid from None
            if C.MSDA_OP in text and C.MSDA_DOMAIN in text:
                found = "is not built" if extension is None else f"did not convert it ({extension})"
                raise CustomOpLibraryError(
                    f"{path} uses the custom node {C.MSDA_DOMAIN}:{C.MSDA_OP}, and its OpenVINO extension {found}. "
                    f"Build it with `{EXTENSION_BUILD}` (needs openvino installed: {EXTRA}), use --engine "
                    "onnxruntime, or re-export the model with `--msda grid_sample` (plain ONNX ops).") from exc
            raise ModelLoadError(f"OpenVINO cannot read {path}: {reason(exc)}. "
                                 "Check that it is an ONNX model written by `sofi-edge export`.") from exc
        check_unique_keys(path)
        spec = _spec_of(model, path)
        config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": precision}
        if threads:
            config["INFERENCE_NUM_THREADS"] = int(threads)
        try:                                            # names are decoded as they are read
            spec.check_graph([p.get_any_name() for p in model.inputs], [p.get_any_name() for p in model.outputs],
                             str(path))
            spec.check_input_shapes({_port_name(p, spec.inputs): (_numpy_type(p), _ov_shape(p))
                                     for p in model.inputs}, str(path))
            spec.check_output_types({n: _numpy_type(p) for p in model.outputs for n in p.get_names()}, str(path))
            # A dynamic batch axis is compiled for batch 1 first (what a photo at a time runs); other batch
            # sizes are compiled when first fed (_for_batch).
            engine = cls(path, model, core, config, spec, threads)
        except UnicodeDecodeError as exc:
            raise not_utf8_names_error(path, exc) from None
        if engine.precision != precision:
            raise PrecisionError(f"OpenVINO compiled {path} at {engine.precision}, not the requested {precision}.")
        return engine

    @property
    def input_names(self) -> list[str]:
        return list(self._inputs)

    @property
    def output_names(self) -> list[str]:
        return list(self._outputs)

    @property
    def batch_size(self) -> int | None:
        return _static_batch(self._model)

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        try:
            batch = int(np.shape(feeds[self._inputs[0]])[0])
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise EngineError(f"OpenVINO inference on {self.path}: no batched input {self._inputs[0]!r} ({exc})") from None
        if batch < 1:
            raise EngineError(f"OpenVINO inference on {self.path}: input {self._inputs[0]!r} has an empty batch")
        try:
            variant = self._for_batch(batch)
        except ModelLoadError as exc:                 # the dynamic graph, compiled only now, was refused
            raise ModelRunError(f"OpenVINO cannot run {self.path} at batch {batch}: {exc}") from None
        request = variant.request
        try:
            # start_async + wait, not infer(): with INFERENCE_NUM_THREADS=1, OpenVINO 2026.5's synchronous
            # infer() drops an exception thrown by a custom op's evaluate (the output is left unwritten),
            # where the asynchronous path raises it (tests/test_openvino_engine.py).
            for name in self._inputs:
                request.set_tensor(name, self._ov.Tensor(np.ascontiguousarray(feeds[name])))
            request.start_async()
            request.wait()
        except Exception as exc:       # e.g. the MSDeformAttn kernel refusing inconsistent shapes
            # The feeds are the runtime's own, made as the metadata says: the model, not the input, is at
            # fault (a graph input of another type, size or rank), as onnxruntime's failures are.
            raise ModelRunError(f"OpenVINO inference on {self.path} failed: {reason(exc)}; the file is malformed "
                                "or was not written by `sofi-edge export`: re-export it") from exc
        # The request reuses its output buffers on the next call: hand out copies.
        return {name: np.array(request.get_tensor(port).data, copy=True)
                for name, port in zip(variant.outputs, variant.compiled.outputs)}
