"""Timing helpers shared by the benchmarks: warm-up, interleaved runs, median and p90, sessions, machine.

Ratios are only trustworthy when both sides ran under the same load, so the
functions here time several callables *interleaved* (one call of each per round)
rather than one after the other.
"""
from __future__ import annotations

import math
import os
import platform
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from custom_ops.paths import CACHE_ENV      # the same root custom_ops uses for build/ and headers/


@dataclass(frozen=True)
class Stats:
    """Latency statistics of one timed callable, in milliseconds."""

    median_ms: float
    p90_ms: float
    mean_ms: float
    min_ms: float
    runs: int

    @classmethod
    def from_seconds(cls, seconds: list[float]) -> "Stats":
        ms = np.asarray(seconds, dtype=np.float64) * 1e3
        return cls(float(np.median(ms)), float(np.percentile(ms, 90)), float(ms.mean()), float(ms.min()), len(ms))

    def to_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Budget:
    """How long to time: ``warmup`` discarded calls, then rounds until ``min_runs`` and ``min_time`` s."""

    warmup: int = 1
    min_runs: int = 5
    min_time: float = 2.0
    max_runs: int = 50

    def rounds(self, round_seconds: float) -> int:
        want = math.ceil(self.min_time / max(round_seconds, 1e-9))
        return int(max(self.min_runs, min(self.max_runs, want)))


# Pause before each timed call. onnxruntime's worker threads spin-wait for a while after a run, and on a
# 2-core host that slowed whichever variant ran next by ~10 % (CTRL-C on OpenVINO: 238 ms right after an
# onnxruntime call, 217 ms after another OpenVINO one; 216 / 216 with this pause).
SETTLE_S = 0.02


def _timed(fn: Callable[[], object], settle: float = 0.0) -> float:
    if settle > 0:
        time.sleep(settle)
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure_interleaved(fns: dict[str, Callable[[], object]], budget: Budget,
                        settle: float = SETTLE_S) -> dict[str, Stats]:
    """Time each callable of ``fns``, one call of each per round, after ``budget.warmup`` rounds.

    The round count comes from the duration of the last warm-up round, so slow
    models get fewer runs; without warm-up it is ``min_runs``. Each timed call follows
    a ``settle`` s pause (the previous variant's threads go idle), and each round runs the
    variants in a fresh order (seeded, so reruns match), so none keeps one predecessor.
    """
    names = list(fns)
    probe: dict[str, float] = {}
    for _ in range(budget.warmup):
        probe = {name: _timed(fns[name], settle) for name in names}
    rounds = budget.rounds(sum(probe.values())) if probe else budget.min_runs
    times: dict[str, list[float]] = {name: [] for name in names}
    order = random.Random(0)
    for _ in range(rounds):
        for name in order.sample(names, len(names)):
            times[name].append(_timed(fns[name], settle))
    return {name: Stats.from_seconds(t) for name, t in times.items()}


def fps(stats: Stats, batch: int) -> float:
    """Images per second from the median latency of a batch (the paper uses the mean; see the README)."""
    return batch / (stats.median_ms / 1e3)


# --------------------------------------------------------------------------- onnxruntime sessions

def ort_session(path: str | Path, threads: int, level: str = "all", *, custom: bool | None = None,
                profile_prefix: str | None = None, ort_fusions: bool = False):
    """A CPU session made by the runtime's factory, with ``threads`` intra-op threads and optimisation ``level``.

    The fusions the runtime turns off on CPU stay off, as in ``Calibrator``, unless
    ``ort_fusions`` asks for onnxruntime's own full set.
    ``custom`` None registers the MSDeformAttn library whenever it is built (as the runtime
    does: a model without the node does not mind), True requires it, False leaves it out.
    """
    from custom_ops import msda
    from runtime.pipeline.session import open_session

    library = "auto" if custom is None else (msda.library_path() if custom else None)
    return open_session(path, providers="cpu", threads=int(threads), custom_ops=library, optimize=level,
                        ort_fusions=ort_fusions, profile_prefix=profile_prefix)


def session_runner(sess, feeds: dict[str, np.ndarray]) -> Callable[[], object]:
    """A no-argument callable running ``sess`` on the graph's inputs from ``feeds``."""
    names = [i.name for i in sess.get_inputs()]
    chosen = {n: feeds[n] for n in names}
    return lambda: sess.run(None, chosen)


# --------------------------------------------------------------------------- machine and cache

def cpu_model() -> str:
    """The CPU model name as lscpu reports it (from /proc/cpuinfo), else platform's guess."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """CPU, core count, load average and library versions (torch only when importable)."""
    import onnxruntime as ort

    info = {"cpu": cpu_model(), "logical_cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "numpy": np.__version__, "onnxruntime": ort.__version__,
            "load_average_start": [round(x, 2) for x in os.getloadavg()]}
    torch = torch_module()
    info["torch"] = torch.__version__ if torch is not None else None
    from importlib import metadata

    try:
        info["openvino"] = metadata.version("openvino")
    except metadata.PackageNotFoundError:
        info["openvino"] = None
    info["cpu_flags"] = sorted(cpu_flags() & {"avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8"})
    return info


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (empty where it cannot be read)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def torch_module():
    """``torch`` when it is installed, else None (the runtime-only install has no PyTorch column)."""
    try:
        import torch
    except ImportError:
        return None
    return torch


def cache_dir(override: str | Path | None = None) -> Path:
    """Folder for exported benchmark models: ``override``, ``$SOFI_EDGE_CACHE/bench`` or ~/.cache/sofi-edge/bench."""
    if override:
        root = Path(override).expanduser()
    elif os.environ.get(CACHE_ENV, "").strip():
        root = Path(os.environ[CACHE_ENV]).expanduser() / "bench"
    else:
        root = Path.home() / ".cache" / "sofi-edge" / "bench"
    root.mkdir(parents=True, exist_ok=True)
    return root.resolve()
