"""What every inference engine offers the pipeline: named inputs in, named outputs out."""
from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from runtime.pipeline.metadata import ModelSpec


@runtime_checkable
class Engine(Protocol):
    """An opened model on one engine (onnxruntime or OpenVINO).

    ``name``: the engine ("onnxruntime" or "openvino"); ``providers``: where it runs
    (ORT provider names, or e.g. ``["openvino:CPU"]``); ``precision``: the inference
    precision it actually runs at ("f32", "bf16").
    """

    name: str
    path: Path
    spec: ModelSpec
    providers: list[str]
    precision: str

    @property
    def input_names(self) -> list[str]: ...

    @property
    def output_names(self) -> list[str]: ...

    @property
    def batch_size(self) -> int | None:
        """The fixed batch size of the graph, or None when the batch axis is dynamic."""

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One inference; ``feeds`` may hold extra inputs, only the graph's are passed."""
