"""Torch side of sofi-edge: exact PyTorch models of SOFI, CTRL-C and MSCC, checkpoints, ONNX export.

The architectures themselves are declared torch-free in ``runtime.archs``.

Names are imported on first use, so ``export.cli_export`` (the ``sofi-edge export`` command's
parser) loads without torch, and the exporter's onnx/onnxscript only when asked for.
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CheckpointError": ".checkpoint", "convert_checkpoint": ".checkpoint", "load_checkpoint": ".checkpoint",
    "load_state_dict_file": ".checkpoint",
    "build_model": ".build", "export_onnx": ".onnx_export",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module 'export' has no attribute {name!r}")


__all__ = list(_EXPORTS)
