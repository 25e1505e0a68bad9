"""A deterministic, realistic network input for export verification (no files, no downloads).

A synthetic street-like picture (facades, windows, ground lines) drawn with OpenCV and
its drawn segments as line queries: enough structure that every part of the network
sees non-trivial values, and different from any fixture.
"""
from __future__ import annotations

import cv2
import numpy as np

from runtime.archs import IMAGE
from runtime.constants import INPUT_SIZE
from runtime.pipeline.image import network_input
from runtime.pipeline.queries import build_queries, stack_queries


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    size = INPUT_SIZE
    img = np.full((size, size, 3), 180, np.uint8)
    img[size // 2:] = (90, 100, 110)
    segs = []
    for _ in range(60):
        x = rng.uniform(0, size)
        top, bottom = rng.uniform(0, size * 0.4), rng.uniform(size * 0.5, size)
        lean = rng.normal(0, 6)
        segs.append((x, top, x + lean, bottom))
    for _ in range(60):
        y = rng.uniform(0, size)
        x0, x1 = rng.uniform(0, size * 0.5), rng.uniform(size * 0.5, size)
        segs.append((x0, y, x1, y + rng.normal(0, 30)))
    segs = np.asarray(segs, np.float32)
    for i, (x1, y1, x2, y2) in enumerate(segs):
        color = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.line(img, (int(x1), int(y1)), (int(x2), int(y2)), color, 1 + i % 3, cv2.LINE_AA)
    return img, segs


def sample_inputs(arch_inputs: tuple[str, ...], batch: int = 1, seed: int = 0) -> dict[str, np.ndarray]:
    """Network inputs for ``batch`` different scenes, built by the runtime's own preprocessing."""
    images, queries = [], []
    for b in range(batch):
        bgr, segs_px = _scene(seed + b)
        images.append(network_input(bgr))
        queries.append(build_queries(segs_px, INPUT_SIZE, INPUT_SIZE))
    out = {IMAGE.name: np.stack(images), **stack_queries(queries)}
    return {k: out[k] for k in arch_inputs}
