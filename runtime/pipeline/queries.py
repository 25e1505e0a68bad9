"""Step 3 — line queries: select, normalise, make homogeneous lines, pad, mask.

Normalised frame (shared by every step after this one): origin at the principal
point = image centre ``(W/2, H/2)``, y down, scale ``ρ = 2/min(W, H)``, so the
short side spans [-1, 1]. Everything is float32 with the official operation
order, so the arrays are bit-identical to the official loaders' (and the fixtures').
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime import constants as C
from runtime.archs import LINE_MASK, LINES, SEGS
from runtime.errors import InvalidOptionError

SELECTIONS: tuple[str, ...] = ("longest", "official")
DEFAULT_SELECTION = "longest"         # deterministic; Calibrator's and the CLI's default
MAX_SEED = 2**32 - 1                # numpy's RandomState takes 0 … 2^32 − 1


@dataclass(frozen=True)
class LineQueries:
    """The network's line inputs for one image, plus which input segment fills each slot."""

    segs: np.ndarray        # [L, 4] float32, normalised endpoints (SOFI's `segs`), 0 in padded slots
    lines: np.ndarray       # [L, 3] float32, unit homogeneous lines, 0 in padded slots
    line_mask: np.ndarray   # [L, 1] float32, 1 = real segment
    index: np.ndarray       # [K] int64, input segment of slot k (K = number of real slots)


def segment_lengths(segments: np.ndarray) -> np.ndarray:
    """Euclidean lengths ``[N]`` float64 of ``[N, 4]`` segments."""
    s = np.asarray(segments, dtype=np.float64)
    return np.hypot(s[:, 2] - s[:, 0], s[:, 3] - s[:, 1])


def select_segments(segments: np.ndarray, num_lines: int = C.NUM_LINES, selection: str = DEFAULT_SELECTION,
                    seed: int | None = 0) -> np.ndarray:
    """Indices ``[K]`` of the segments that fill the ``num_lines`` slots, in slot order.

    Fewer segments than slots: all of them, in detection order (both selections).
    Otherwise ``"longest"`` keeps the ``num_lines`` longest in detection order (the
    fixtures' deterministic rule; ties keep the earlier segment), and ``"official"``
    draws ``num_lines`` with replacement, weighted by length, from
    ``np.random.RandomState(seed)`` — what the official loaders do after ``np.random.seed(seed)``.
    """
    n = len(segments)
    if selection not in SELECTIONS:
        raise InvalidOptionError(f"unknown segment selection {selection!r}; choose one of {SELECTIONS}.")
    if num_lines > n:
        return np.arange(n, dtype=np.int64)
    length = segment_lengths(segments)
    if selection == "longest":
        return np.sort(np.argsort(-length, kind="stable")[:num_lines]).astype(np.int64)
    return np.random.RandomState(seed).choice(n, num_lines, replace=True, p=length / length.sum()).astype(np.int64)


def normalise_segments(segments: np.ndarray, width: int, height: int) -> np.ndarray:
    """Pixel segments ``[N, 4]`` → normalised float32 ``[N, 4]``: ``ρ·(x − W/2), ρ·(y − H/2)``."""
    s = np.asarray(segments, dtype=np.float32)
    rho = 2.0 / min(width, height)
    out = np.empty_like(s)
    out[:, 0::2] = (s[:, 0::2] - width / 2) * rho
    out[:, 1::2] = (s[:, 1::2] - height / 2) * rho
    return out


def homogeneous_lines(segs: np.ndarray) -> np.ndarray:
    """Normalised segments ``[N, 4]`` → unit lines ``(x1, y1, 1) × (x2, y2, 1) / max(‖·‖, 1e-6)``, ``[N, 3]``."""
    x1, y1, x2, y2 = segs[:, 0], segs[:, 1], segs[:, 2], segs[:, 3]
    lines = np.stack([y1 - y2, x2 - x1, x1 * y2 - y1 * x2], axis=1)
    norm = np.linalg.norm(lines, axis=1, keepdims=True)
    return lines / np.maximum(norm, np.float32(1e-6))


def build_queries(segments_px: np.ndarray, width: int, height: int, num_lines: int = C.NUM_LINES,
                  selection: str = DEFAULT_SELECTION, seed: int | None = 0) -> LineQueries:
    """The padded ``segs``/``lines``/``line_mask`` inputs for one image's pixel segments ``[N, 4]``."""
    segments_px = np.asarray(segments_px, dtype=np.float32).reshape(-1, 4)
    index = select_segments(segments_px, num_lines, selection, seed)
    k = len(index)
    segs = np.zeros((num_lines, 4), np.float32)
    lines = np.zeros((num_lines, 3), np.float32)
    mask = np.zeros((num_lines, 1), np.float32)
    segs[:k] = normalise_segments(segments_px[index], width, height)
    lines[:k] = homogeneous_lines(segs[:k])
    mask[:k] = 1.0
    return LineQueries(segs, lines, mask, index)


def stack_queries(queries: list[LineQueries]) -> dict[str, np.ndarray]:
    """Batch ``[B, L, ·]`` arrays named as the exported graphs name their inputs."""
    return {SEGS.name: np.stack([q.segs for q in queries]),
            LINES.name: np.stack([q.lines for q in queries]),
            LINE_MASK.name: np.stack([q.line_mask for q in queries])}
