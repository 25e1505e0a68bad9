"""Which engine opens a model: the caller's choice, or ``auto``'s measured rule.

The rule (docs/engines.md has the measurements behind it): OpenVINO, when it is
installed, runs on the CPU and can read the model (SOFI's custom-op export needs
its ``msda_openvino`` extension built) — except SOFI's custom-op export on a CPU
that is not Intel's, which onnxruntime ran faster (AMD EPYC: OpenVINO at 0.84× in
two runs; an Intel Xeon: 1.12–1.19×); onnxruntime otherwise — always for CUDA,
which OpenVINO does not drive. A model OpenVINO cannot open under ``auto`` is
opened by onnxruntime instead, and ``Opened.reason`` says why.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

from runtime.pipeline.engines.base import Engine
from runtime.errors import EngineError, SofiEdgeError

ENGINE_CHOICES: tuple[str, ...] = ("auto", "onnxruntime", "openvino")


@dataclass
class Opened:
    """An engine and why it was picked."""

    engine: Engine
    requested: str
    reason: str


def openvino_installed() -> bool:
    """Whether the openvino package can be found (without importing it)."""
    try:
        return importlib.util.find_spec("openvino") is not None
    except ValueError:                 # sys.modules["openvino"] is None: import blocked
        return False


INTEL = "GenuineIntel"


def cpu_vendor() -> str:
    """The CPU's vendor string (``vendor_id`` of /proc/cpuinfo: "GenuineIntel", "AuthenticAMD"), or ""."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return ""


def custom_op_graph(model_path) -> bool:
    """Whether the file's metadata says its deformable attention is the custom op (SOFI's custom export);
    False where it cannot be read (the engines then say what is wrong with the file)."""
    from runtime.pipeline.metadata import read_props_raw
    from runtime.pipeline.metadata_schema import PREFIX
    from runtime.pipeline.session import model_file_problem

    path = Path(model_path)
    if model_file_problem(path):             # a FIFO would block the read: the engine names the problem
        return False
    try:
        return read_props_raw(path).get(PREFIX + "msda") == "custom"
    except (SofiEdgeError, OSError):
        return False


def slower_on_openvino(model_path, vendor: str) -> bool:
    """The measured exception to "OpenVINO is faster on the CPU": SOFI's custom-op graph off Intel CPUs (an
    unknown vendor counts as not Intel: onnxruntime is the engine without OpenVINO too). The vendor is tested
    first, so on Intel CPUs the file's metadata is not read."""
    return vendor != INTEL and custom_op_graph(model_path)


def _wants_cuda(providers) -> bool:
    if providers in ("cuda",):
        return True
    if providers in (None, "auto"):
        from runtime.pipeline.session import CUDA, resolve_providers
        return CUDA in resolve_providers(providers)
    if isinstance(providers, (list, tuple)):
        return any((p if isinstance(p, str) else p[0]) != "CPUExecutionProvider" for p in providers)
    return False


def _open(name: str, model_path, providers, threads, custom_ops, precision) -> Engine:
    if name == "openvino":
        from runtime.pipeline.engines.openvino_engine import OpenVINOEngine
        return OpenVINOEngine.open(model_path, providers, threads, custom_ops, precision)
    from runtime.pipeline.engines.ort_engine import OnnxRuntimeEngine
    return OnnxRuntimeEngine.open(model_path, providers, threads, custom_ops, precision)


def open_engine(model_path: str | Path, engine: str = "auto", providers=None, threads: int | None = None,
                custom_ops: str | Path | None = "auto", precision: str = "f32") -> Opened:
    """Open ``model_path`` on ``engine`` ("auto", "onnxruntime", "openvino"); see the module docstring."""
    if engine not in ENGINE_CHOICES:
        raise EngineError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINE_CHOICES)}.")
    if engine != "auto":
        return Opened(_open(engine, model_path, providers, threads, custom_ops, precision), engine, "requested")
    if not openvino_installed():
        reason = "auto: openvino is not installed"
    elif _wants_cuda(providers):
        reason = "auto: a CUDA provider was asked for or is available (OpenVINO runs on the CPU here)"
    elif slower_on_openvino(model_path, vendor := cpu_vendor()):
        reason = (f"auto: SOFI's custom-op graph ran faster on onnxruntime than on OpenVINO on a CPU that is not "
                  f"Intel's ({vendor or 'vendor unknown'}; docs/engines.md)")
    else:
        try:
            opened = _open("openvino", model_path, providers, threads, custom_ops, precision)
        except SofiEdgeError as exc:
            reason = f"auto: OpenVINO could not open it ({exc})"
        else:
            return Opened(opened, engine, "auto: OpenVINO is installed and can read the model; it was the faster "
                                           "CPU engine for this graph in docs/engines.md")
    return Opened(_open("onnxruntime", model_path, providers, threads, custom_ops, precision), engine, reason)
