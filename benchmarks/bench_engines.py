"""Engines and precisions side by side: onnxruntime against OpenVINO f32, bf16 and int8, batch 1.

For one arch every variant is timed interleaved (one call of each per round); each
runs on the fixture inputs and its camera (pitch, roll, vertical FoV, decoded as the
runtime decodes) is compared with the onnxruntime fp32 baseline: the custom-op
export for SOFI (today's runtime path), the one export for CTRL-C and MSCC.

A precision is only labelled what the compiled model runs: bf16 is asked for with
INFERENCE_PRECISION_HINT and checked on the compiled model and on its execution
graph (ops that really run in bf16), and is reported "not available" where the CPU
lacks AVX512_BF16/AMX; int8 likewise needs u8/i8 ops in the execution graph.
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from runtime.pipeline.decode import decode_outputs
from runtime.pipeline.metadata import OUTPUT_SEMANTICS

from .common import Budget, fps, measure_interleaved, ort_session, session_runner
from .exports import ensure_int8

ANGLES: tuple[str, ...] = ("pitch", "roll", "vfov")
ORT, OV = "onnxruntime", "openvino"


def openvino_status() -> tuple[bool, bool, str]:
    """(openvino installed, MSDeformAttn extension built, why not) — building the extension if needed."""
    from runtime.pipeline.engines.choice import openvino_installed

    if not openvino_installed():
        return False, False, "openvino is not installed (pip install 'sofi-edge[openvino]')"
    try:
        from custom_ops.build import build_msda_openvino

        build_msda_openvino()
    except Exception as exc:           # no compiler or SDK: OpenVINO still runs the decomposed exports
        return True, False, f"{type(exc).__name__}: {exc}"
    return True, True, ""


def ov_engine(path: Path, threads: int, precision: str = "f32"):
    """The runtime's OpenVINO engine on ``path`` (latency hint, ``threads``, ``precision``)."""
    from runtime.pipeline.engines.openvino_engine import OpenVINOEngine

    return OpenVINOEngine.open(path, "cpu", threads, "auto", precision)


def engine_runner(engine, feeds: dict[str, np.ndarray]) -> Callable[[], object]:
    chosen = {n: feeds[n] for n in engine.input_names}
    return lambda: engine.run(chosen)


COMPUTE_LAYERS: frozenset[str] = frozenset({"FullyConnected", "MatMul", "Convolution", "GroupConvolution"})


def exec_precisions(engine) -> dict[str, int]:
    """How many of the execution graph's dense layers (MatMul, FullyConnected, convolutions) run at each
    precision (OpenVINO's ``runtimePrecision``): what a bf16 or int8 label has to be backed by."""
    counts: dict[str, int] = {}
    for op in engine.compiled.get_runtime_model().get_ordered_ops():
        info = op.get_rt_info()
        if "runtimePrecision" in info and info["layerType"].astype(str) in COMPUTE_LAYERS:
            p = info["runtimePrecision"].astype(str)
            counts[p] = counts.get(p, 0) + 1
    return counts


def camera_of(outputs: dict[str, np.ndarray], arch: str, case) -> dict[str, float]:
    w, h = case.size
    cal = decode_outputs(arch, outputs, w, h, protocol=case.protocol, semantics=OUTPUT_SEMANTICS[arch])
    return {"pitch": cal.pitch, "roll": cal.roll, "vfov": cal.vfov}


def _ort_run(sess) -> Callable[[dict], dict]:
    names = [o.name for o in sess.get_outputs()]
    inputs = [i.name for i in sess.get_inputs()]
    return lambda feeds: dict(zip(names, sess.run(None, {k: feeds[k] for k in inputs})))


def variants(arch: str, models: dict[str, Path], threads: int, ov_ok: bool, ov_custom_ok: bool,
             log=print) -> tuple[dict[str, dict], list[dict]]:
    """Variant name → {"run": feeds → outputs, "timer": feeds → callable, "engine", "precision", ...},
    and the rows of variants that are not available here (with the reason).

    ``models``: mode (``decomposed``, ``custom``) → fp32 export.
    """
    from runtime.pipeline.engines.openvino_engine import cpu_precisions

    out: dict[str, dict] = {}
    missing: list[dict] = []
    base_mode = "custom" if "custom" in models else "decomposed"
    for mode, path in models.items():
        sess = ort_session(path, threads)
        out[f"{ORT}/{mode}/f32"] = {"engine": ORT, "mode": mode, "precision": "f32", "run": _ort_run(sess),
                                    "timer": lambda feeds, s=sess: session_runner(s, feeds)}
    try:
        int8 = ensure_int8(models[base_mode], log)
        sess = ort_session(int8, threads)
        out[f"{ORT}/{base_mode}/int8"] = {"engine": ORT, "mode": base_mode, "precision": "int8 (dynamic, MatMul)",
                                         "run": _ort_run(sess), "timer": lambda feeds, s=sess: session_runner(s, feeds)}
    except Exception as exc:           # quantiser missing or failing: say so
        missing.append({"variant": f"{ORT}/{base_mode}/int8", "reason": f"{type(exc).__name__}: {exc}"})
    if not ov_ok:
        missing.append({"variant": f"{OV}/*", "reason": "openvino is not installed (pip install 'sofi-edge[openvino]')"})
        return out, missing
    have = cpu_precisions()
    for mode, path in models.items():
        if mode == "custom" and not ov_custom_ok:
            missing.append({"variant": f"{OV}/custom/*", "reason": "the msda_openvino extension is not built "
                                                                  "(python -m custom_ops.build msda_openvino)"})
            continue
        for precision in ("f32", "bf16"):
            name = f"{OV}/{mode}/{precision}"
            if precision not in have:
                missing.append({"variant": name, "reason": f"this CPU has no native {precision} in OpenVINO "
                                                           f"(capabilities {', '.join(have)}: no AVX512_BF16/AMX)"})
                continue
            eng = ov_engine(path, threads, precision)
            ops = exec_precisions(eng)
            if precision == "bf16" and not ops.get("bf16"):
                missing.append({"variant": name, "reason": f"compiled, but no op runs in bf16 ({ops})"})
                continue
            out[name] = {"engine": OV, "mode": mode, "precision": eng.precision, "exec_precisions": ops,
                         "run": eng.run, "timer": lambda feeds, e=eng: engine_runner(e, feeds)}
    # OpenVINO's own int8 path is NNCF post-training quantisation (a heavy extra dependency, not installed);
    # what OpenVINO can run without it is the onnxruntime-quantised graph above.
    name = f"{OV}/{base_mode}/int8"
    try:
        eng = ov_engine(ensure_int8(models[base_mode], log), threads, "f32")
        ops = exec_precisions(eng)
        if not (ops.get("u8") or ops.get("i8")):
            missing.append({"variant": name, "reason": f"the dynamic-INT8 graph compiles, but no op runs in "
                                                       f"u8/i8 ({ops}); OpenVINO's own INT8 (NNCF) is not installed"})
        else:
            out[name] = {"engine": OV, "mode": base_mode, "precision": "int8 (dynamic, MatMul)",
                         "exec_precisions": ops, "run": eng.run, "timer": lambda feeds, e=eng: engine_runner(e, feeds)}
    except Exception as exc:
        missing.append({"variant": name, "reason": f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}"})
    return out, missing


def bench_engines(arch: str, models: dict[str, Path], cases, threads: int, budget: Budget, ov_ok: bool,
                  ov_custom_ok: bool, log=print) -> list[dict]:
    """One row per engine/mode/precision: latency, FPS, speed-up and camera deviation vs the onnxruntime baseline."""
    from .inputs import batch_feeds

    found, missing = variants(arch, models, threads, ov_ok, ov_custom_ok, log)
    base_mode = "custom" if "custom" in models else "decomposed"
    reference = f"{ORT}/{base_mode}/f32"
    feeds = batch_feeds(cases, 1)
    stats = measure_interleaved({name: v["timer"](feeds) for name, v in found.items()}, budget)
    ref_cams = [camera_of(found[reference]["run"](c.feeds), arch, c) for c in cases]
    ref_ms = stats[reference].median_ms
    rows = []
    for name, st in stats.items():
        v = found[name]
        cams = [camera_of(v["run"](c.feeds), arch, c) for c in cases]
        dev = {a: float(max(abs(g[a] - r[a]) for g, r in zip(cams, ref_cams))) for a in ANGLES}
        rows.append({"arch": arch, "variant": name, "engine": v["engine"], "mode": v["mode"],
                     "precision": v["precision"], "exec_precisions": v.get("exec_precisions"), "batch": 1,
                     "threads": threads, "available": True, **st.to_dict(), "fps": round(fps(st, 1), 4),
                     "speedup_vs_reference": round(ref_ms / st.median_ms, 4), "reference": reference,
                     "max_abs_deviation_deg": {k: round(x, 6) for k, x in dev.items()}})
    for m in missing:
        rows.append({"arch": arch, "variant": m["variant"], "available": False, "reason": m["reason"],
                     "batch": 1, "threads": threads})
    log(f"  {arch} engines t{threads}: " + ", ".join(f"{n} {s.median_ms:.0f}" for n, s in stats.items()) + " ms"
        + "".join(f"; {m['variant']} not available" for m in missing))
    return rows
