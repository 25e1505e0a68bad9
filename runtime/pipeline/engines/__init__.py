"""Inference engines behind one interface (``Engine``): onnxruntime and, optionally, OpenVINO.

>>> engine = open_engine("sofi.onnx", engine="auto", threads=2)
>>> engine.name, engine.run(feeds)

``engine="auto"`` follows the measured rule in ``runtime.pipeline.engines.choice``; the
onnxruntime engine is the session factory's (``runtime.pipeline.session.open_model``).
"""
from __future__ import annotations

from runtime.pipeline.engines.base import Engine
from runtime.pipeline.engines.choice import ENGINE_CHOICES, Opened, open_engine

__all__ = ["ENGINE_CHOICES", "Engine", "Opened", "open_engine"]
