"""The whole benchmark behind ``sofi-edge bench``: exports, FLOPs, models, profiles, end to end, variants, goals.

``run_suite(options)`` returns one JSON-ready dict (schema in ``report.py``'s
docstring); every figure in it was measured in this call.
"""
from __future__ import annotations

import datetime as _dt
import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks import PARTS
from runtime.archs import ARCHS
from runtime.constants import DEFAULT_OPSET
from runtime.pipeline.session import read_spec

from . import gemm
from .bench_e2e import bench_e2e
from .bench_engines import bench_engines, openvino_status
from .bench_models import CUSTOM, DECOMPOSED, OPENVINO_BACKENDS, OV_CUSTOM, OV_DECOMPOSED, TORCH, bench_arch, torch_model
from .bench_variants import bench_variants
from .common import Budget, cache_dir, machine_info, torch_module
from .exports import BenchError, ensure_export, source_digest, weights_tag
from .flops import count_flops
from .inputs import batch_feeds, load_cases
from .profile import profile_session

SCHEMA = 1
PAPER_GPU_FPS = {"ctrlc": 22.6, "mscc": 18.0, "sofi": 21.6}   # SOFI paper, network only, batch 1, GPU
GOAL_OUTSIDE = 0.15
GOAL_PEAK = 0.60
GOAL_CUSTOM_SPEEDUP = 3.0
GOAL_ENGINE_SPEEDUP = {"sofi": 1.3, "ctrlc": 1.15, "mscc": 1.15}   # best engine vs today's onnxruntime path


@dataclass
class Options:
    archs: tuple[str, ...] = ARCHS
    threads: tuple[int, ...] = (1, 2)
    batches: tuple[int, ...] = (1, 4)
    budget: Budget = field(default_factory=Budget)
    parts: tuple[str, ...] = PARTS
    cache: Path | None = None
    checkpoints: dict[str, Path] = field(default_factory=dict)
    opset: int = DEFAULT_OPSET
    fixtures: Path | None = None
    use_torch: bool = True
    profile_runs: int = 2
    engine: str = "auto"           # auto: every engine installed; onnxruntime / openvino: that one only


def _log_default(msg: str) -> None:
    print(msg, flush=True)


def custom_op_status() -> tuple[bool, str]:
    """Whether the native MSDeformAttn library is usable (building it if needed), and why not."""
    try:
        from custom_ops.build import build_msda

        build_msda()
        from custom_ops import msda as custom_ops

        custom_ops.library_path()
    except Exception as exc:          # no compiler, no headers, no package: the column is just absent
        return False, f"{type(exc).__name__}: {exc}"
    return True, ""


def prepare_models(opts: Options, log) -> tuple[dict[str, dict[str, Path]], dict]:
    """arch → {backend: ONNX file}, and notes (weights, custom-op availability) for the JSON."""
    folder = cache_dir(opts.cache)
    custom_ok, why = custom_op_status()
    if not custom_ok:                 # its rows and goals are absent from the report: say why, here
        log(f"custom op not available, so no {CUSTOM} rows: {why}")
    ov_ok, ov_custom_ok, ov_why = openvino_status() if opts.engine != "onnxruntime" else (False, False, "--engine")
    if opts.engine == "openvino" and not ov_ok:
        raise BenchError(f"--engine openvino: {ov_why}")
    models, notes = {}, {"cache": str(folder), "source_digest": source_digest(), "custom_op": custom_ok,
                         "custom_op_error": why, "openvino": ov_ok, "openvino_extension": ov_custom_ok,
                         "openvino_error": ov_why, "weights": {}}
    for arch in opts.archs:
        ckpt = opts.checkpoints.get(arch)
        notes["weights"][arch] = "random (speed only)" if ckpt is None else f"checkpoint {Path(ckpt).name} ({weights_tag(ckpt)})"
        log(f"{arch}: export (cache {folder})")
        decomposed = ensure_export(folder, arch, "grid_sample", opts.opset, ckpt, log)
        models[arch] = {DECOMPOSED: decomposed}
        uses_msda = read_spec(decomposed).msda != "none"
        if uses_msda and (custom_ok or ov_custom_ok):
            models[arch][CUSTOM] = ensure_export(folder, arch, "custom", opts.opset, ckpt, log)
        if ov_ok:
            models[arch][OV_DECOMPOSED] = decomposed
            if uses_msda and ov_custom_ok:
                models[arch][OV_CUSTOM] = models[arch][CUSTOM]
        if not custom_ok:
            models[arch].pop(CUSTOM, None)
        if opts.engine == "openvino":
            models[arch] = {b: p for b, p in models[arch].items() if b in OPENVINO_BACKENDS}
    notes["openvino_models"] = ov_ok
    return models, notes


def export_modes(arch: str, opts: Options, log) -> dict[str, Path]:
    """mode → fp32 export for the engines part (the same cached files as the models part)."""
    folder = cache_dir(opts.cache)
    ckpt = opts.checkpoints.get(arch)
    modes = {"decomposed": ensure_export(folder, arch, "grid_sample", opts.opset, ckpt, log)}
    if read_spec(modes["decomposed"]).msda != "none":
        modes["custom"] = ensure_export(folder, arch, "custom", opts.opset, ckpt, log)
    return modes


def run_suite(opts: Options, log=_log_default) -> dict:
    """Run the selected parts and return the results dict."""
    unknown = set(opts.parts) - set(PARTS)
    if unknown:
        raise BenchError(f"unknown benchmark part(s) {sorted(unknown)}; choose from {', '.join(PARTS)}.")
    if any(a not in ARCHS for a in opts.archs):
        raise BenchError(f"unknown arch in {opts.archs}; choose from {', '.join(ARCHS)}.")
    started = _dt.datetime.now(_dt.timezone.utc)
    torch = torch_module() if opts.use_torch else None
    out: dict = {"schema": SCHEMA, "created": started.isoformat(timespec="seconds"), "machine": machine_info(),
                 "settings": {"archs": list(opts.archs), "threads": list(opts.threads), "batches": list(opts.batches),
                              "warmup": opts.budget.warmup, "min_runs": opts.budget.min_runs,
                              "min_time_s": opts.budget.min_time, "max_runs": opts.budget.max_runs,
                              "parts": list(opts.parts), "opset": opts.opset,
                              "pytorch": torch is not None},
                 "paper_gpu_fps": PAPER_GPU_FPS}
    cases = load_cases(opts.fixtures)                  # first: a bad --fixtures is said before the exports
    models, notes = prepare_models(opts, log)
    out["exports"] = {**notes, "files": {a: {b: Path(p).name for b, p in m.items()} for a, m in models.items()}}
    out["inputs"] = [{"name": c.name, "size": list(c.size), "segments": int(len(c.segments)), "source": c.source}
                     for c in cases]
    flops = {arch: count_flops(next(iter(m.values())), 1) for arch, m in models.items()}
    out["flops"] = {arch: f.to_dict() for arch, f in flops.items()}
    top_threads = max(opts.threads)

    if "models" in opts.parts:
        log("model-only latency")
        out["models"], out["gemm"] = [], []
        fallback = fallback_peaks(opts.threads)
        for arch, files in models.items():
            net = torch_model(arch, opts.checkpoints.get(arch)) if torch is not None else None
            rows, refs = bench_arch(arch, files, cases, opts.budget, list(opts.threads), list(opts.batches), net,
                                    flops[arch].gflops, fallback, log)
            out["models"] += rows
            out["gemm"] += refs
            del net
        out["gemm_limit"] = summarise_gemm(out["gemm"])
    if "engines" in opts.parts:
        log("engines and precisions")
        out["engines"] = []
        for arch in models:
            out["engines"] += bench_engines(arch, export_modes(arch, opts, log), cases, top_threads, opts.budget,
                                            notes["openvino"], notes["openvino_extension"], log)
    if "profile" in opts.parts:
        log("onnxruntime profiles")
        out["profiles"] = []
        for arch, files in models.items():
            for backend, path in files.items():
                if backend in OPENVINO_BACKENDS:
                    continue
                prof = profile_session(path, batch_feeds(cases, 1), top_threads, opts.profile_runs)
                prof["ops"] = prof["ops"][:12]
                out["profiles"].append({"arch": arch, "backend": backend, "batch": 1, "threads": top_threads, **prof})
    if "e2e" in opts.parts:
        log("end to end")
        out["e2e"] = []
        for arch, files in models.items():
            backend = next(b for b in (CUSTOM, OV_CUSTOM, DECOMPOSED, OV_DECOMPOSED) if b in files)
            out["e2e"] += bench_e2e(arch, backend, files[backend], cases, top_threads, opts.budget, log,
                                    engine=opts.engine)
    if "variants" in opts.parts:
        log("onnxruntime variants")
        out["variants"] = []
        for arch, files in models.items():
            modes = {"decomposed": files[DECOMPOSED], **({"custom": files[CUSTOM]} if CUSTOM in files else {})}
            out["variants"] += bench_variants(arch, modes, cases, top_threads, opts.budget, log)
    out["goals"] = evaluate_goals(out)
    out["machine"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    out["seconds"] = round((_dt.datetime.now(_dt.timezone.utc) - started).total_seconds(), 1)
    return out


def fallback_peaks(threads: tuple[int, ...]) -> dict[int, float] | None:
    """numpy GEMM GFLOP/s per thread count from fresh interpreters, where numpy's BLAS threads cannot be set here.

    None where they can: then the limit is sampled in the same rounds as the models instead.
    """
    if gemm.set_blas_threads(max(threads)):
        return None
    return {t: statistics.median(gemm.measure_peak(t)["numpy"]) for t in threads}


def summarise_gemm(refs: list[dict]) -> dict:
    """Per probe and thread count: the median and best of the group medians (GFLOP/s)."""
    out: dict = {}
    for r in refs:
        out.setdefault(r["backend"], {}).setdefault(str(r["threads"]), []).append(r["gflops_per_s"])
    return {probe: {t: {"median_gflops": round(statistics.median(v), 2), "best_gflops": round(max(v), 2),
                        "groups": len(v)} for t, v in per.items()} for probe, per in out.items()}


def _best_ort(rows: list[dict], arch: str, batch: int, threads: int) -> dict | None:
    """The fastest onnxruntime row of a setting (OpenVINO's rows are the engine goals' business: counted here,
    they let "onnxruntime is faster than PyTorch" pass where only OpenVINO was)."""
    cands = [r for r in rows if r["arch"] == arch and r["batch"] == batch and r["threads"] == threads
             and r["backend"] in (DECOMPOSED, CUSTOM)]
    return min(cands, key=lambda r: r["median_ms"], default=None)


def _row(rows: list[dict], arch: str, backend: str, batch: int, threads: int) -> dict | None:
    return next((r for r in rows if r["arch"] == arch and r["backend"] == backend and r["batch"] == batch
                 and r["threads"] == threads), None)


def evaluate_goals(res: dict) -> list[dict]:
    """The issue's goals, each with the measured value, the target and met/missed (None: not measured)."""
    goals, rows = [], res.get("models", [])
    threads = res["settings"]["threads"]
    top = max(threads)
    for arch in res["settings"]["archs"]:
        ratios = []
        for b in res["settings"]["batches"]:
            for t in threads:
                torch_row, best = _row(rows, arch, TORCH, b, t), _best_ort(rows, arch, b, t)
                if torch_row and best:
                    ratios.append((torch_row["median_ms"] / best["median_ms"], b, t, best["backend"]))
        worst = min(ratios, default=None)
        goals.append({"id": f"ort_faster_than_pytorch.{arch}", "target": "> 1.0x in every batch/thread setting",
                      "value": None if worst is None else round(worst[0], 3), "met": None if worst is None else worst[0] > 1.0,
                      "detail": "" if worst is None else f"slowest setting: batch {worst[1]}, {worst[2]} threads "
                                                        f"({worst[3]}); all: " + ", ".join(
                                                            f"b{b}/t{t} {r:.2f}x" for r, b, t, _ in ratios)})
    e2e = [r for r in res.get("e2e", []) if r["arch"] == "sofi"]
    if e2e:
        worst = max(e2e, key=lambda r: r["outside_fraction"])
        goals.append({"id": "sofi_outside_model", "target": f"<= {GOAL_OUTSIDE:.0%} of the model time",
                      "value": worst["outside_fraction"], "met": worst["outside_fraction"] <= GOAL_OUTSIDE,
                      "detail": ", ".join(f"{r['image']} {r['outside_fraction']:.1%} ({r['outside_model_ms']:.0f} of "
                                          f"{r['stages']['model']['median_ms']:.0f} ms, {r['backend']})" for r in e2e)})
    best = _best_ort(rows, "sofi", 1, top)
    if best is not None and "peak_fraction" in best:
        others = [r for r in rows if r["arch"] == "sofi" and r["backend"] == best["backend"]]
        goals.append({"id": "sofi_gemm_fraction", "target": f">= {GOAL_PEAK:.0%} of the numpy GEMM limit",
                      "value": best["peak_fraction"], "met": best["peak_fraction"] >= GOAL_PEAK,
                      "detail": f"{best['backend']} batch 1, {top} threads: {best['gflops_per_s']:.0f} GFLOP/s; "
                                + ", ".join(f"b{r['batch']}/t{r['threads']} {r.get('peak_fraction', 0):.0%}" for r in others)})
    goals += engine_goals(res)
    custom, dec = _row(rows, "sofi", CUSTOM, 1, top), _row(rows, "sofi", DECOMPOSED, 1, top)
    if custom and dec:
        ratio = dec["median_ms"] / custom["median_ms"]
        goals.append({"id": "sofi_custom_vs_decomposed", "target": f">= {GOAL_CUSTOM_SPEEDUP:.0f}x at {top} threads",
                      "value": round(ratio, 3), "met": ratio >= GOAL_CUSTOM_SPEEDUP,
                      "detail": f"batch 1: decomposed {dec['median_ms']:.0f} ms, custom {custom['median_ms']:.0f} ms"})
    return goals


def engine_goals(res: dict) -> list[dict]:
    """Best engine against today's onnxruntime path (SOFI: the custom op), from the models part (f32, same
    rounds) and, with precision variants, from the engines part (their camera deviation in the detail)."""
    goals, rows = [], res.get("models", [])
    top = max(res["settings"]["threads"])
    for arch in res["settings"]["archs"]:
        target = GOAL_ENGINE_SPEEDUP[arch]
        base = _row(rows, arch, CUSTOM if arch == "sofi" else DECOMPOSED, 1, top)
        cands = [r for r in rows if r["arch"] == arch and r["batch"] == 1 and r["threads"] == top
                 and r["backend"] != TORCH]
        if base and cands:
            best = min(cands, key=lambda r: r["median_ms"])
            ratio = base["median_ms"] / best["median_ms"]
            goals.append({"id": f"best_engine_f32.{arch}", "target": f">= {target}x vs {base['backend']} (b1, t{top})",
                          "value": round(ratio, 3), "met": ratio >= target,
                          "detail": f"best {best['backend']} {best['median_ms']:.0f} ms vs {base['median_ms']:.0f} ms; "
                                    + ", ".join(f"{r['backend']} {base['median_ms'] / r['median_ms']:.2f}x" for r in cands)})
        variants = [r for r in res.get("engines", []) if r["arch"] == arch and r.get("available")]
        if variants:
            best = max(variants, key=lambda r: r["speedup_vs_reference"])
            d = best["max_abs_deviation_deg"]
            goals.append({"id": f"best_engine_any_precision.{arch}", "target": f">= {target}x vs {best['reference']}",
                          "value": best["speedup_vs_reference"], "met": best["speedup_vs_reference"] >= target,
                          "detail": f"{best['variant']} ({best['precision']}); deviation from fp32: pitch "
                                    f"{d['pitch']:.2g}°, roll {d['roll']:.2g}°, vFoV {d['vfov']:.2g}°"})
    return goals
