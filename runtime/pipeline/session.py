"""Step 5 — the onnxruntime session: providers, threads, the custom-op library, the model's spec.

One session per model file, created once with the MSDeformAttn library registered
whenever it is available (a model without the custom node does not mind), and the
model's metadata read from that same session.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from runtime import constants as C
from runtime.errors import CustomOpLibraryError, ModelLoadError, ProviderError
from runtime.pipeline.metadata import ModelSpec

CPU, CUDA = "CPUExecutionProvider", "CUDAExecutionProvider"
PROVIDER_CHOICES: tuple[str, ...] = ("auto", "cpu", "cuda")
_BUILD_COMMAND = "python -m custom_ops.build"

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
    """The built MSDeformAttn library, or None where it is not built (or custom_ops is absent)."""
    try:
        from custom_ops import msda as custom_ops
        path = custom_ops.library_path()
    except Exception:     # not built, not installed or failing to import: all mean "no library"
        return None
    return Path(path) if path and Path(path).is_file() else None


def build_command() -> str:
    try:
        from custom_ops.paths import BUILD_COMMAND
    except ImportError:
        return _BUILD_COMMAND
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
    return list(providers)


def _session_options(threads: int | None, library: Path | None, optimize: bool = True) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.log_severity_level = 4          # ORT's warnings and errors (e.g. CUDA fallbacks) are reported by us instead
    if not optimize:                   # e.g. only reading metadata: skip the graph optimisations
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    if threads:
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
    if library is not None:
        # What custom_ops.register(so) does, for the default library or an explicitly given one.
        so.register_custom_ops_library(str(library))
    return so


def _needs_custom_op(exc: Exception) -> bool:
    # ORT says e.g. "Fatal error: sofi_edge:MSDeformAttn(-1) is not a registered function/op".
    text = str(exc)
    return C.MSDA_OP in text and C.MSDA_DOMAIN in text


def open_model(model_path: str | Path, providers: str | list[str] | None = None, threads: int | None = None,
               custom_ops: str | Path | None = "auto", optimize: bool = True) -> LoadedModel:
    """Create the session and read the model's spec.

    ``custom_ops``: "auto" registers the built MSDeformAttn library when there is one,
    a path registers that file, None registers nothing. ``optimize=False`` skips ORT's
    graph optimisations (quicker to open, slower to run).
    """
    path = Path(model_path)
    if not path.is_file():
        raise ModelLoadError(f"model file not found: {path}; export one with `sofi-edge export`.")
    library = custom_op_library() if custom_ops == "auto" else (Path(custom_ops) if custom_ops else None)
    wanted = resolve_providers(providers)
    try:
        options = _session_options(threads, library, optimize)
    except Exception as exc:
        raise CustomOpLibraryError(f"cannot load the custom-op library {library}: {exc}. Rebuild it with "
                                   f"`{build_command()}`.") from exc
    try:
        session = ort.InferenceSession(str(path), options, providers=wanted,
                                       disabled_optimizers=disabled_optimizers(wanted))
    except Exception as exc:
        if _needs_custom_op(exc):
            found = "is not registered" if library is None else f"did not load from {library}"
            raise CustomOpLibraryError(
                f"{path} uses the custom node {C.MSDA_DOMAIN}:{C.MSDA_OP}, and its library {found}. Build it "
                f"with `{build_command()}`, or re-export the model with `--msda grid_sample` "
                f"(plain ONNX ops).") from exc
        raise ModelLoadError(f"onnxruntime cannot load {path}: {exc}. Check that it is an ONNX model written "
                             "by `sofi-edge export`.") from exc
    spec = ModelSpec.from_props(dict(session.get_modelmeta().custom_metadata_map), source=str(path))
    used = session.get_providers()
    if providers == "cuda" and CUDA not in used:
        raise ProviderError(f"CUDA was requested but onnxruntime could not use a GPU for {path} "
                            "(no device or CUDA/cuDNN libraries missing); use --provider cpu.")
    names = {i.name for i in session.get_inputs()}
    missing = [n for n in spec.inputs if n not in names]
    if missing:
        raise ModelLoadError(f"{path}: metadata declares inputs {missing} the graph lacks; re-export the model.")
    spec.check_graph([i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()], str(path))
    return LoadedModel(path=path, session=session, spec=spec, providers=used)
