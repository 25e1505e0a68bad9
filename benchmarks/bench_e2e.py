"""End-to-end ``Calibrator.calibrate`` latency, split into its stages.

Each round runs the runtime's own stage functions in the order ``Calibrator``
calls them, timing each — image decode (JPEG file → BGR), LSD, line queries,
preprocessing (crop/resize/normalise and batching), the model, postprocessing
(outputs → camera) — and then one whole ``calibrate(path)`` call, so the stage
sum can be checked against the real call under the same load.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from runtime.archs import IMAGE
from runtime.pipeline.calibrator import Calibrator
from runtime.pipeline.decode import decode_outputs
from runtime.pipeline.image import load_bgr, network_input
from runtime.pipeline.lines import detect_segments
from runtime.pipeline.queries import build_queries, stack_queries

from .common import Budget, Stats

STAGES: tuple[str, ...] = ("decode", "lsd", "queries", "preprocess", "model", "postprocess")


def staged_calibrate(cal: Calibrator, path: Path) -> tuple[dict[str, float], int]:
    """One calibration of ``path`` through the stage functions: seconds per stage and the segment count."""
    spec, t = cal.spec, {}
    start = time.perf_counter()
    bgr = load_bgr(path)
    t["decode"] = time.perf_counter() - start
    h, w = bgr.shape[:2]

    start = time.perf_counter()
    segs = detect_segments(bgr, cal.lines_backend, min_length=spec.min_line_length)
    t["lsd"] = time.perf_counter() - start

    start = time.perf_counter()
    queries = build_queries(segs, w, h, spec.num_lines, cal.selection, cal.seed)
    t["queries"] = time.perf_counter() - start

    start = time.perf_counter()
    tensor = network_input(bgr, spec.input_size, spec.mean, spec.std, cal.protocol)
    feeds = {IMAGE.name: np.stack([tensor]), **stack_queries([queries])}
    t["preprocess"] = time.perf_counter() - start

    start = time.perf_counter()
    outputs = cal.model.run(feeds)
    t["model"] = time.perf_counter() - start

    start = time.perf_counter()
    decode_outputs(spec.arch, outputs, w, h, protocol=cal.protocol, segments=segs[queries.index],
                   semantics=spec.output_semantics or None, model_file=str(cal.model.path),
                   lines_backend=cal.lines_backend)
    t["postprocess"] = time.perf_counter() - start
    return t, len(segs)


def write_photos(cases, folder: Path) -> list[tuple[str, Path]]:
    """The cases' photos as JPEG files (quality 95), what a user hands to ``calibrate``."""
    out = []
    for case in cases:
        path = folder / f"{case.name}.jpg"
        cv2.imwrite(str(path), case.bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
        out.append((case.name, path))
    return out


def bench_e2e(arch: str, backend: str, model_path: Path, cases, threads: int, budget: Budget,
              log=print, engine: str = "onnxruntime") -> list[dict]:
    """One row per photo: stage medians, their sum, the whole call, and the share outside the model.

    ``engine``: the Calibrator's (``auto`` follows its rule; the row names the engine that ran)."""
    if engine == "onnxruntime" and backend.startswith("ov-"):
        engine = "openvino"
    cal = Calibrator(model_path, providers="cpu", threads=threads, engine=engine)
    rows = []
    with tempfile.TemporaryDirectory(prefix="sofi-edge-bench-") as tmp:
        for name, path in write_photos(cases, Path(tmp)):
            for _ in range(budget.warmup):
                cal.calibrate(path)
            first, _ = staged_calibrate(cal, path)
            rounds = budget.rounds(2 * sum(first.values()))
            per_stage: dict[str, list[float]] = {s: [] for s in STAGES}
            whole, count = [], 0
            for _ in range(rounds):
                times, count = staged_calibrate(cal, path)
                for s in STAGES:
                    per_stage[s].append(times[s])
                start = time.perf_counter()
                cal.calibrate(path)
                whole.append(time.perf_counter() - start)
            stages = {s: Stats.from_seconds(v) for s, v in per_stage.items()}
            model_ms = stages["model"].median_ms
            outside = sum(st.median_ms for s, st in stages.items() if s != "model")
            case = next(c for c in cases if c.name == name)
            rows.append({
                "arch": arch, "backend": backend, "engine": cal.engine, "threads": threads, "image": name,
                "size": list(case.size), "segments": count, "lines_backend": cal.lines_backend,
                "protocol": cal.protocol, "stages": {s: st.to_dict() for s, st in stages.items()},
                "stage_sum_ms": round(outside + model_ms, 3), "calibrate": Stats.from_seconds(whole).to_dict(),
                "outside_model_ms": round(outside, 3), "outside_fraction": round(outside / model_ms, 6)})
            log(f"  {arch} {backend} ({cal.engine}) {name}: model {model_ms:.0f} ms, outside {outside:.1f} ms "
                f"({100 * outside / model_ms:.1f}%), calibrate {Stats.from_seconds(whole).median_ms:.0f} ms")
    return rows
