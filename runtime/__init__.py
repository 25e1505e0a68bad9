"""sofi-edge runtime: numpy + OpenCV + onnxruntime only, never torch.

``Calibrator``, ``Calibration``, ``detect_segments`` and ``decode_outputs`` are
imported on first use, so ``import runtime.constants`` (the exporter does) stays light.
"""
from __future__ import annotations

_EXPORTS = {
    "Calibrator": ".pipeline.calibrator",
    "Calibration": ".pipeline.calibration",
    "detect_segments": ".pipeline.lines",
    "decode_outputs": ".pipeline.decode",
    "ClassicalCalibrator": ".classical.calibrator",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module 'runtime' has no attribute {name!r}")


__all__ = list(_EXPORTS)
