"""Benchmark inputs: the official fixture cases (photo, segments, network tensors), torch-free.

The fixtures (``tests/fixtures/official``, the repository's copy: a 640×480 street and a 1200×900
mosaic) give realistic line counts and the reference inputs that the variant
deviations are measured on. Where they are absent, two ``runtime.evaluation.synth`` street scenes go
through the runtime's own preprocessing instead, so the benchmark still runs.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.archs import IMAGE, get_arch
from runtime.errors import SofiEdgeError
from runtime.evaluation import synth
from runtime.pipeline.image import network_input
from runtime.pipeline.lines import detect_segments
from runtime.pipeline.queries import build_queries, stack_queries

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "official"
CASES: tuple[str, ...] = ("street", "mosaic")
_TENSORS = {name: f"input_{name}" for name in get_arch("sofi").input_names}   # the fixtures' array names


@dataclass
class Case:
    """One photo with the network inputs made from it (batch 1) and the protocol they follow."""

    name: str
    bgr: np.ndarray                        # [H, W, 3] uint8
    segments: np.ndarray                   # [K, 4] float32 px, the selected segments in slot order
    feeds: dict[str, np.ndarray]           # image [1,3,S,S], lines [1,L,3], line_mask [1,L,1], segs [1,L,4]
    protocol: str = "resize"
    source: str = "fixture"

    @property
    def size(self) -> tuple[int, int]:
        return int(self.bgr.shape[1]), int(self.bgr.shape[0])


def _fixture_case(folder: Path, name: str) -> Case | None:
    path = folder / f"sofi.{name}.npz"          # SOFI's file has all four inputs; the others share them
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            feeds = {k: np.ascontiguousarray(data[v]) for k, v in _TENSORS.items()}
            return Case(name, data["image_bgr"], data["selected_segments_px"].astype(np.float32), feeds)
    except (OSError, KeyError, ValueError) as exc:    # a file of another layout, or no .npz at all
        raise SofiEdgeError(f"{path} is not an official fixture case ({exc}); check --fixtures.") from None


def _synth_case(name: str, seed: int) -> Case:
    bgr = synth.sample(seed, 0, 640, 480).image            # a rendered street with real LSD structure
    segs = detect_segments(bgr)
    q = build_queries(segs, bgr.shape[1], bgr.shape[0])
    feeds = {IMAGE.name: network_input(bgr, protocol="resize")[None], **stack_queries([q])}
    return Case(name, bgr, segs[q.index], feeds, source="synth")


def load_cases(folder: Path | None = None) -> list[Case]:
    """The fixture cases from ``folder`` (default ``tests/fixtures/official``), else two synthetic street scenes."""
    given = folder is not None
    folder = Path(folder) if folder else FIXTURES
    cases = [c for c in (_fixture_case(folder, n) for n in CASES) if c is not None]
    if not cases and given:                     # a folder the user named: not quietly replaced by renders
        raise SofiEdgeError(f"--fixtures {folder} holds none of the cases {', '.join(f'sofi.{n}.npz' for n in CASES)}.")
    return cases or [_synth_case(f"synth{i}", i) for i in range(2)]


def batch_feeds(cases: list[Case], batch: int) -> dict[str, np.ndarray]:
    """``batch`` images cycling through ``cases``, stacked: ``[batch, ...]`` per input."""
    picks = [cases[i % len(cases)] for i in range(batch)]
    return {k: np.concatenate([c.feeds[k] for c in picks]) for k in picks[0].feeds}
