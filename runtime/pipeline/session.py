"""Step 5 — the onnxruntime session: providers, threads, the custom-op library, the model's spec.

One session per model file, created once with the MSDeformAttn library registered
whenever it is available (a model without the custom node does not mind), and the
model's metadata read from that same session.
"""
from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from custom_ops import msda
from custom_ops.paths import BUILD_COMMAND
from runtime.errors import CustomOpLibraryError, ModelLoadError, ProviderError
from runtime.pipeline.metadata import (ModelSpec, check_unique_keys, not_utf8_error, not_utf8_names_error,
                                       read_props_raw)

CPU, CUDA = "CPUExecutionProvider", "CUDAExecutionProvider"
PROVIDER_CHOICES: tuple[str, ...] = ("auto", "cpu", "cuda")
OPT_LEVELS: tuple[str, ...] = ("disable", "basic", "extended", "all")

# onnxruntime graph fusions that make a CPU session slower. SkipLayerNormFusion turns each residual
# Add + LayerNormalization into one SkipLayerNormalization, whose CPU kernel (onnxruntime 1.32) takes
# 2.3-4.4x as long as the two ops it replaces at SOFI's encoder size (benchmarks/bench_fusions.py),
# and every encoder and decoder layer has two or three of them. CUDA's fused kernel is the fast one,
# so sessions that may use CUDA keep it.
CPU_SLOW_FUSIONS: tuple[str, ...] = ("SkipLayerNormFusion",)


def disabled_optimizers(providers: list) -> list[str]:
    """The onnxruntime optimizers to turn off for a session on ``providers`` (ORT names or (name, options))."""
    names = [p if isinstance(p, str) else p[0] for p in providers]
    return [] if CUDA in names else list(CPU_SLOW_FUSIONS)


@dataclass
class LoadedModel:
    """An open model: its session, its declared spec and what it runs on."""

    path: Path
    session: ort.InferenceSession
    spec: ModelSpec
    providers: list[str]

    @property
    def batch_size(self) -> int | None:
        """The fixed batch size of the graph, or None when the batch axis is dynamic."""
        dim = self.session.get_inputs()[0].shape[0]
        return dim if isinstance(dim, int) else None

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One session call; ``feeds`` may hold extra inputs, only the graph's are passed."""
        names = [i.name for i in self.session.get_inputs()]
        outputs = self.session.run(None, {n: feeds[n] for n in names})
        return dict(zip((o.name for o in self.session.get_outputs()), outputs))


def custom_op_library() -> Path | None:
    """The built MSDeformAttn library, or None where it is not built."""
    try:
        path = msda.library_path()
    except CustomOpLibraryError:
        return None
    return path if path.is_file() else None


def build_command() -> str:
    """The command that builds the native libraries (kept for callers of the earlier name)."""
    return BUILD_COMMAND


def resolve_providers(providers: str | list[str] | tuple[str, ...] | None = None) -> list[str]:
    """ORT provider list for ``None``/"auto" (CUDA when onnxruntime-gpu has it, else CPU), "cpu", "cuda", or a list."""
    available = ort.get_available_providers()
    if providers is None or providers == "auto":
        return [CUDA, CPU] if CUDA in available else [CPU]
    if providers == "cpu":
        return [CPU]
    if providers == "cuda":
        if CUDA not in available:
            raise ProviderError(
                f"CUDA was requested but this onnxruntime ({ort.__version__}) has no CUDA provider "
                f"(available: {', '.join(available)}); install onnxruntime-gpu=={ort.__version__} "
                "instead of onnxruntime, or use --provider cpu.")
        return [CUDA, CPU]
    if isinstance(providers, str):
        raise ProviderError(f"unknown provider {providers!r}; choose one of {PROVIDER_CHOICES} or pass ORT names.")
    names = provider_names(providers)
    unknown = [n for n in names if n not in ort.get_all_providers()]
    if unknown:                                      # onnxruntime's own error blamed the model file
        raise ProviderError(f"unknown onnxruntime provider(s) {unknown}; onnxruntime's names end in "
                            f"ExecutionProvider (this one has: {', '.join(available)}).")
    missing = [n for n in names if n not in available]
    if missing:                                      # onnxruntime would warn and run on the CPU instead
        raise ProviderError(f"provider(s) {missing} were requested but this onnxruntime ({ort.__version__}) "
                            f"lacks them (available: {', '.join(available)}).")
    return list(providers)


def provider_names(providers: list | tuple) -> list[str]:
    """The names in an explicit provider list (each a name, or ``(name, options)`` as onnxruntime takes)."""
    if not isinstance(providers, (list, tuple)):
        raise ProviderError(f"providers must be 'auto', 'cpu', 'cuda' or a list of onnxruntime names, got "
                            f"{type(providers).__name__}.")
    names = []
    for entry in providers:                          # onnxruntime takes tuples only, not lists, for the pairs
        name = entry[0] if isinstance(entry, tuple) and len(entry) == 2 and isinstance(entry[1], dict) else entry
        if not isinstance(name, str):
            raise ProviderError(f"a provider is a name or a (name, options dict) tuple, got {entry!r}.")
        names.append(name)
    return names


def library_path(custom_ops: str | Path) -> Path:
    """A custom-op library as given: a path with a folder in it is taken from the current folder (``Path``
    drops a leading ``./``, and dlopen looked a bare name up on the system's library path instead); a bare
    file name is left to that search."""
    text = str(custom_ops)
    return Path(custom_ops).absolute() if os.sep in text or (os.altsep and os.altsep in text) else Path(custom_ops)


def graph_level(optimize: bool | str) -> ort.GraphOptimizationLevel:
    """onnxruntime's graph optimisation level for ``optimize`` (True = "all", False = "disable", or a name)."""
    name = ("all" if optimize else "disable") if isinstance(optimize, bool) else optimize
    levels = {"disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
              "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
              "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
              "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
    if name not in levels:
        raise ProviderError(f"unknown graph optimisation level {name!r}; choose one of {OPT_LEVELS}.")
    return levels[name]


def session_options(threads: int | None = None, library: Path | None = None, optimize: bool | str = True,
                    profile_prefix: str | None = None) -> ort.SessionOptions:
    """The runtime's ``SessionOptions``: quiet log, ``threads`` intra-op threads (one inter-op), the library."""
    so = ort.SessionOptions()
    so.log_severity_level = 4          # ORT's warnings and errors (e.g. CUDA fallbacks) are reported by us instead
    so.graph_optimization_level = graph_level(optimize)
    if threads:
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = str(profile_prefix)
    if library is not None:
        # What custom_ops.msda.register(so) does, for the default library or an explicitly given one.
        so.register_custom_ops_library(str(library))
    return so


def _needs_custom_op(exc: Exception) -> bool:
    # ORT says "Fatal error: sofi_edge:MSDeformAttn(-1) is not a registered function/op"; other errors that
    # name the node (six inputs: "Node with schema(sofi_edge::MSDeformAttn:1) has input size 6") are the file's.
    text = str(exc)
    return f"{msda.DOMAIN}:{msda.OP}" in text and "is not a registered" in text


def model_file_problem(path: Path) -> str | None:
    """Why ``path`` is no model file to open (missing, a folder, a FIFO or device), or None."""
    if not path.exists():
        return f"model file not found: {path}; export one with `sofi-edge export`."
    if path.is_dir():
        return f"{path} is a folder, not a model file; give the exported .onnx file."
    if not path.is_file():
        return f"{path} is not a regular file (a FIFO, device or socket); give the exported .onnx file."
    return None


def open_session(model: str | Path | bytes, *, providers: str | list | None = None, threads: int | None = None,
                 custom_ops: str | Path | None = "auto", optimize: bool | str = True, ort_fusions: bool = False,
                 profile_prefix: str | None = None) -> ort.InferenceSession:
    """The one place an onnxruntime session is made: the runtime's onnxruntime engine, the benchmarks and
    ``sofi-edge export --verify`` use it (``runtime.pipeline.engines.open_engine`` picks the engine).

    ``model``: a file or serialised ONNX bytes. ``providers``: see :func:`resolve_providers`.
    ``custom_ops``: "auto" registers the built MSDeformAttn library when there is one,
    a path registers that file, None registers nothing. ``optimize``: True/False or a
    level name (``OPT_LEVELS``). The fusions that are slow on CPU (:func:`disabled_optimizers`)
    stay off unless ``ort_fusions`` asks for onnxruntime's own full set.
    """
    source = model if isinstance(model, bytes) else Path(model)
    name = "the model" if isinstance(source, bytes) else str(source)
    if isinstance(source, Path) and (why := model_file_problem(source)):
        raise ModelLoadError(why)
    library = custom_op_library() if custom_ops == "auto" else (library_path(custom_ops) if custom_ops else None)
    wanted = resolve_providers(providers)
    level = graph_level(optimize)
    try:
        options = session_options(threads, library, optimize, profile_prefix)
    except Exception as exc:
        raise CustomOpLibraryError(f"cannot load the custom-op library {library}: {exc}. Rebuild it with "
                                   f"`{BUILD_COMMAND}`.") from exc
    # The fusions exist from level "extended" on; below it there is nothing to turn off.
    fused = int(level) >= int(ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED) and not ort_fusions
    disabled = disabled_optimizers(wanted) if fused else []
    # onnxruntime's Python layer retries a failed session on its fallback providers and prints a banner
    # on stdout (into --json) saying so: on the CPU alone that retry is the same failure, made twice.
    # Where CUDA was wanted the retry on the CPU is kept, and the banner goes to stderr.
    fallback = CUDA in wanted
    try:
        with contextlib.redirect_stdout(sys.stderr) if fallback else contextlib.nullcontext():
            return ort.InferenceSession(source if isinstance(source, bytes) else str(source), options,
                                        providers=wanted, disabled_optimizers=disabled,
                                        enable_fallback=int(fallback))
    except Exception as exc:         # onnxruntime raises its own pybind exception types
        if _needs_custom_op(exc):
            found = "is not registered" if library is None else f"did not load from {library}"
            raise CustomOpLibraryError(
                f"{name} uses the custom node {msda.DOMAIN}:{msda.OP}, and its library {found}. Build it "
                f"with `{BUILD_COMMAND}`, or re-export the model with `--msda grid_sample` "
                f"(plain ONNX ops).") from exc
        why = " ".join(str(exc).split())           # one line: onnxruntime's may span several
        raise ModelLoadError(f"onnxruntime cannot load {name}: {why[:600]}. Check that it is an ONNX model written "
                             "by `sofi-edge export`.") from exc


def open_model(model_path: str | Path, providers: str | list[str] | None = None, threads: int | None = None,
               custom_ops: str | Path | None = "auto", optimize: bool = True) -> LoadedModel:
    """Create the session and read the model's spec.

    ``custom_ops``: "auto" registers the built MSDeformAttn library when there is one,
    a path registers that file, None registers nothing. ``optimize=False`` skips ORT's
    graph optimisations (quicker to open, slower to run).
    """
    path = Path(model_path)
    session = open_session(path, providers=providers, threads=threads, custom_ops=custom_ops, optimize=optimize)
    check_unique_keys(path)
    try:
        props = dict(session.get_modelmeta().custom_metadata_map)
    except UnicodeDecodeError as exc:                   # a key or value that is not UTF-8, anyone's
        raise not_utf8_error(path, exc) from None
    spec = ModelSpec.from_props(props, source=str(path))
    used = session.get_providers()
    if providers == "cuda" and CUDA not in used:
        raise ProviderError(f"CUDA was requested but onnxruntime could not use a GPU for {path} "
                            "(no device or CUDA/cuDNN libraries missing); use --provider cpu.")
    unused = [n for n in provider_names(providers) if n not in used] if isinstance(providers, (list, tuple)) else []
    if unused:                                       # the session fell back to the CPU
        raise ProviderError(f"provider(s) {unused} were requested but onnxruntime could not use them for {path} "
                            f"(it runs on {used}); check the device and its libraries, or ask for the CPU.")
    try:                                                # names and types are decoded as they are read
        inputs = [(i.name, _ort_element(i.type), _ort_shape(i.shape)) for i in session.get_inputs()]
        outputs = [(o.name, o.type) for o in session.get_outputs()]
    except UnicodeDecodeError as exc:
        raise not_utf8_names_error(path, exc) from None
    spec.check_graph([name for name, _, _ in inputs], [name for name, _ in outputs], str(path))
    spec.check_input_shapes({name: (dtype, shape) for name, dtype, shape in inputs}, str(path))
    for name, kind in outputs:
        if not kind.startswith("tensor("):          # a sequence or map: np.asarray of it raised ValueError per image
            raise ModelLoadError(f"{path}: graph output {name!r} is {kind}, not a tensor; the file is malformed "
                                 "or was not written by `sofi-edge export`: re-export it.")
    spec.check_output_types({name: _ort_element(kind) for name, kind in outputs}, str(path))
    return LoadedModel(path=path, session=session, spec=spec, providers=used)


def _ort_element(kind: str) -> str:
    """onnxruntime's ``tensor(float)`` as numpy names its element type ("float32"); ONNX's own name where
    numpy has no such type (``bfloat16``, ``float8e4m3fn``, ``int4``)."""
    inner = kind[len("tensor("):-1] if kind.startswith("tensor(") and kind.endswith(")") else kind
    return {"float": "float32", "double": "float64"}.get(inner, inner)


def _ort_shape(shape) -> tuple | None:
    """onnxruntime's input shape with None for each dynamic axis; None when the graph declares none
    (onnxruntime then gives an empty list, as for a scalar: neither is what the runtime feeds)."""
    if not shape:
        return None
    return tuple(d if isinstance(d, int) and d >= 0 else None for d in shape)


def read_spec(model_path: str | Path) -> ModelSpec:
    """Read the spec of an ONNX file through onnxruntime (no onnx package needed).

    The session is created as the runtime creates it (custom-op library registered
    when built), without graph optimisations. A model with the custom node and no
    library is read from its protobuf instead (``model_props``). To run the model
    too, use :func:`open_model` (one session for both).
    """
    try:
        return open_model(model_path, providers="cpu", optimize=False).spec
    except CustomOpLibraryError:
        return ModelSpec.from_props(read_props_raw(Path(model_path)), source=str(model_path))
