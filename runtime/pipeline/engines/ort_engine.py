"""The onnxruntime engine: a thin face over ``runtime.pipeline.session.open_model``."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.errors import PrecisionError
from runtime.pipeline.session import LoadedModel, open_model

NAME = "onnxruntime"


class OnnxRuntimeEngine:
    """A model opened by the session factory (providers, threads, custom-op library, spec)."""

    name = NAME
    precision = "f32"

    def __init__(self, model: LoadedModel) -> None:
        self.model = model
        self.path, self.spec, self.providers = model.path, model.spec, model.providers

    @classmethod
    def open(cls, model_path: str | Path, providers=None, threads: int | None = None,
             custom_ops: str | Path | None = "auto", precision: str = "f32") -> "OnnxRuntimeEngine":
        if precision != "f32":
            # ORT's CPU provider has no bf16 switch for an fp32 graph; never run f32 under another label.
            raise PrecisionError(f"precision {precision!r} is not available on onnxruntime (it runs the exported "
                                 "fp32 graph); use --engine openvino for bf16, or precision 'f32'.")
        return cls(open_model(model_path, providers, threads, custom_ops))

    @property
    def session(self):
        return self.model.session

    @property
    def input_names(self) -> list[str]:
        return [i.name for i in self.model.session.get_inputs()]

    @property
    def output_names(self) -> list[str]:
        return [o.name for o in self.model.session.get_outputs()]

    @property
    def batch_size(self) -> int | None:
        return self.model.batch_size

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.model.run(feeds)
