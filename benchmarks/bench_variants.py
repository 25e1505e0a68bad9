"""onnxruntime variants of each export: graph optimisation levels, ORT's own fusions, dynamic INT8, FP16.

For one arch every variant is timed interleaved (batch 1, one thread count), and
each runs on the fixture inputs; the camera it gives (pitch, roll, vertical FoV,
decoded as the runtime decodes) is compared with the fp32 decomposed model at
``ORT_ENABLE_ALL``, the reference for every deviation.
"""
from __future__ import annotations

from pathlib import Path

from runtime.pipeline.decode import decode_outputs
from runtime.pipeline.metadata import OUTPUT_SEMANTICS
from runtime.pipeline.session import OPT_LEVELS

from .common import Budget, fps, measure_interleaved, ort_session, session_runner
from .exports import ensure_fp16, ensure_int8

REFERENCE = "decomposed/all"
ANGLES: tuple[str, ...] = ("pitch", "roll", "vfov")


ORT_FUSIONS = "all-ort-fusions"     # level "all" with every onnxruntime fusion, the CPU-slow ones too


def variant_models(models: dict[str, Path], log=print) -> dict[str, tuple[Path, str]]:
    """Variant name → (ONNX file, optimisation level): every level of each mode, then for the fastest mode
    onnxruntime's full fusion set, INT8 and FP16.

    ``models``: mode (``decomposed``, ``custom``) → fp32 file. INT8 and FP16 are
    made from the custom-op export where there is one (the mode a user runs).
    """
    out = {f"{mode}/{level}": (path, level) for mode, path in models.items() for level in OPT_LEVELS}
    base_mode = "custom" if "custom" in models else "decomposed"
    base = models[base_mode]
    out[f"{base_mode}/{ORT_FUSIONS}"] = (base, ORT_FUSIONS)
    out[f"{base_mode}/int8"] = (ensure_int8(base, log), "all")
    out[f"{base_mode}/fp16"] = (ensure_fp16(base, log), "all")
    return out


def variant_session(path: Path, threads: int, level: str):
    """The session of one variant: an optimisation level, or ``ORT_FUSIONS`` (``all`` with every fusion)."""
    if level == ORT_FUSIONS:
        return ort_session(path, threads, "all", ort_fusions=True)
    return ort_session(path, threads, level)


def cameras(sess, arch: str, cases) -> list[dict[str, float]]:
    """Pitch, roll and vertical FoV (degrees) the session gives for each case (the fixtures' resize protocol)."""
    names = [o.name for o in sess.get_outputs()]
    inputs = [i.name for i in sess.get_inputs()]
    out = []
    for case in cases:
        result = dict(zip(names, sess.run(None, {k: case.feeds[k] for k in inputs})))
        w, h = case.size
        cal = decode_outputs(arch, result, w, h, protocol=case.protocol, semantics=OUTPUT_SEMANTICS[arch])
        out.append({"pitch": cal.pitch, "roll": cal.roll, "vfov": cal.vfov})
    return out


def deviation(got: list[dict[str, float]], ref: list[dict[str, float]]) -> dict[str, float]:
    """Largest absolute difference per angle over the cases, degrees."""
    return {a: float(max(abs(g[a] - r[a]) for g, r in zip(got, ref))) for a in ANGLES}


def bench_variants(arch: str, models: dict[str, Path], cases, threads: int, budget: Budget, log=print) -> list[dict]:
    """One row per variant: latency, FPS, speed-up over the reference, camera deviation from it."""
    from .inputs import batch_feeds

    variants = variant_models(models, log)
    sessions = {name: variant_session(path, threads, level) for name, (path, level) in variants.items()}
    feeds = batch_feeds(cases, 1)
    stats = measure_interleaved({name: session_runner(s, feeds) for name, s in sessions.items()}, budget)
    reference = cameras(sessions[REFERENCE], arch, cases)
    ref_ms = stats[REFERENCE].median_ms
    rows = []
    for name, st in stats.items():
        cams = cameras(sessions[name], arch, cases)
        mode, kind = name.split("/")
        rows.append({"arch": arch, "variant": name, "mode": mode, "level": variants[name][1],
                     "precision": kind if kind in ("int8", "fp16") else "fp32", "batch": 1, "threads": threads,
                     **st.to_dict(), "fps": round(fps(st, 1), 4), "speedup_vs_reference": round(ref_ms / st.median_ms, 4),
                     "max_abs_deviation_deg": {k: round(v, 6) for k, v in deviation(cams, reference).items()},
                     "cameras": [{k: round(v, 4) for k, v in c.items()} for c in cams]})
    log(f"  {arch} variants t{threads}: " + ", ".join(f"{n} {s.median_ms:.0f}" for n, s in stats.items()) + " ms")
    return rows
