"""Benchmark results (the dict of ``suite.run_suite``) → a markdown report and a PNG chart drawn with OpenCV.

JSON layout (schema 1): ``machine``, ``settings``, ``exports``, ``inputs``,
``flops[arch]`` (``gflops`` per image), ``models`` (one row per arch, backend,
batch, threads: ``median_ms``, ``p90_ms``, ``fps``, ``gflops_per_s``,
``peak_fraction``), ``gemm`` / ``gemm_limit`` (the GEMM probes timed in the same
rounds), ``profiles`` (op type → ms per run), ``e2e`` (stage medians per photo),
``variants`` (speed and camera deviation), ``goals``, ``paper_gpu_fps``.

    python -m benchmarks.report results.json [--md out.md] [--png out.png]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from runtime.archs import ARCH_SPECS
from runtime.pipeline.files import encoded_image, replace_file
from runtime.pipeline.image import save_image

from .bench_models import BACKENDS as BACKEND_ORDER

ARCH_NAMES = {name: spec.display for name, spec in ARCH_SPECS.items()}
STAGE_COLORS = {"decode": (180, 119, 31), "lsd": (14, 127, 255), "queries": (44, 160, 44),
                "preprocess": (40, 39, 214), "model": (189, 103, 148), "postprocess": (75, 86, 140)}  # BGR
BACKEND_COLORS = {"pytorch": (40, 39, 214), "ort-decomposed": (14, 127, 255), "ort-custom": (44, 160, 44),
                  "ov-decomposed": (180, 119, 31), "ov-custom": (148, 103, 189)}


def _archs(res: dict) -> list[str]:
    return list(res["settings"]["archs"])


def _find(rows, **kw) -> dict | None:
    return next((r for r in rows if all(r.get(k) == v for k, v in kw.items())), None)


def _fmt(v: float | None, digits: int = 0) -> str:
    return "—" if v is None else f"{v:,.{digits}f}"


def _backend_label(arch: str, backend: str, res: dict) -> str:
    if backend in ("ort-decomposed", "ov-decomposed") and res["flops"][arch]["gmacs_by_op"].get("GridSample", 0) == 0:
        return "onnxruntime" if backend == "ort-decomposed" else "OpenVINO f32"   # no deformable attention: one export
    return {"pytorch": "PyTorch eager", "ort-decomposed": "onnxruntime, decomposed",
            "ort-custom": "onnxruntime, custom op", "ov-decomposed": "OpenVINO f32, decomposed",
            "ov-custom": "OpenVINO f32, custom op (extension)"}[backend]


def models_table(res: dict) -> list[str]:
    """The headline table: latency per batch/thread setting, FPS, GFLOP/s, fraction of the GEMM limit."""
    rows = res.get("models", [])
    settings = [(b, t) for b in res["settings"]["batches"] for t in res["settings"]["threads"]]
    top = max(res["settings"]["threads"])
    head = (["model", "backend", "GFLOP/img"] + [f"b{b}·t{t} ms (p90)" for b, t in settings]
            + [f"FPS b{b}·t{top}" for b in res["settings"]["batches"]]
            + [f"GFLOP/s b1·t{top}", "% GEMM limit", "vs PyTorch b1"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 3 + "---:|" * (len(head) - 3)]
    for arch in _archs(res):
        torch_b1 = _find(rows, arch=arch, backend="pytorch", batch=1, threads=top)
        for backend in BACKEND_ORDER:
            if not _find(rows, arch=arch, backend=backend):
                continue
            cells = [ARCH_NAMES[arch], _backend_label(arch, backend, res), _fmt(res["flops"][arch]["gflops"], 1)]
            for b, t in settings:
                r = _find(rows, arch=arch, backend=backend, batch=b, threads=t)
                cells.append("—" if r is None else f"{r['median_ms']:,.0f} ({r['p90_ms']:,.0f})")
            for b in res["settings"]["batches"]:
                r = _find(rows, arch=arch, backend=backend, batch=b, threads=top)
                cells.append(_fmt(r and r["fps"], 2))
            r1 = _find(rows, arch=arch, backend=backend, batch=1, threads=top)
            cells.append(_fmt(r1 and r1.get("gflops_per_s"), 0))
            cells.append("—" if not r1 or "peak_fraction" not in r1 else f"{100 * r1['peak_fraction']:.0f}%")
            cells.append("—" if not (r1 and torch_b1) else f"{torch_b1['median_ms'] / r1['median_ms']:.2f}×")
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def gemm_table(res: dict) -> list[str]:
    limit = res.get("gemm_limit", {})
    if not limit:
        return []
    lines = ["| GEMM probe (2048³ fp32) | " + " | ".join(f"{t} thread{'s' * (t != '1')} GFLOP/s (median / best)"
                                                       for t in sorted(next(iter(limit.values())))) + " |",
             "|---|" + "---:|" * len(next(iter(limit.values())))]
    names = {"gemm-numpy": "numpy matmul (the limit)", "gemm-ort": "onnxruntime MatMul (MLAS)"}
    for probe, per in limit.items():
        lines.append(f"| {names.get(probe, probe)} | " + " | ".join(
            f"{v['median_gflops']:.0f} / {v['best_gflops']:.0f}" for _, v in sorted(per.items())) + " |")
    return lines


def e2e_table(res: dict) -> list[str]:
    from .bench_e2e import STAGES

    rows = res.get("e2e", [])
    if not rows:
        return []
    lines = ["| model | photo | segments | " + " | ".join(f"{s} ms" for s in STAGES)
             + " | outside model | `calibrate` ms |", "|---|---|" + "---:|" * (len(STAGES) + 3)]
    for r in rows:
        lines.append(f"| {ARCH_NAMES[r['arch']]} ({r.get('engine', r['backend'])}) | {r['image']} {r['size'][0]}×{r['size'][1]} | "
                     f"{r['segments']} | " + " | ".join(f"{r['stages'][s]['median_ms']:.1f}" for s in STAGES)
                     + f" | {100 * r['outside_fraction']:.1f}% | {r['calibrate']['median_ms']:.0f} |")
    return lines


def variants_table(res: dict) -> list[str]:
    rows = res.get("variants", [])
    if not rows:
        return []
    lines = ["| model | variant | ms | FPS | speed-up | Δpitch ° | Δroll ° | ΔvFoV ° |", "|---|---|" + "---:|" * 6]
    for r in rows:
        d = r["max_abs_deviation_deg"]
        lines.append(f"| {ARCH_NAMES[r['arch']]} | {r['variant']} | {r['median_ms']:,.0f} | {r['fps']:.2f} | "
                     f"{r['speedup_vs_reference']:.2f}× | {d['pitch']:.2g} | {d['roll']:.2g} | {d['vfov']:.2g} |")
    return lines


def engines_table(res: dict) -> list[str]:
    rows = res.get("engines", [])
    if not rows:
        return []
    lines = ["| model | engine / export / precision | ms | FPS | speed-up | Δpitch ° | Δroll ° | ΔvFoV ° | runs as |",
             "|---|---|" + "---:|" * 6 + "---|"]
    for r in rows:
        if not r.get("available"):
            lines.append(f"| {ARCH_NAMES[r['arch']]} | {r['variant']} | — | — | — | — | — | — | not available: "
                         f"{r['reason']} |")
            continue
        d = r["max_abs_deviation_deg"]
        ops = r.get("exec_precisions")
        runs = r["precision"] + (" (dense layers: " + ", ".join(f"{v} {k}" for k, v in sorted(ops.items())) + ")"
                                 if ops else "")
        lines.append(f"| {ARCH_NAMES[r['arch']]} | {r['variant']} | {r['median_ms']:,.0f} | {r['fps']:.2f} | "
                     f"{r['speedup_vs_reference']:.2f}× | {d['pitch']:.2g} | {d['roll']:.2g} | {d['vfov']:.2g} | {runs} |")
    return lines


def profile_table(res: dict, top: int = 6) -> list[str]:
    rows = res.get("profiles", [])
    if not rows:
        return []
    lines = ["| model | backend | run ms | top op types (ms per run, share) |", "|---|---|---:|---|"]
    for r in rows:
        ops = ", ".join(f"{o['op']} {o['ms']:.0f} ({100 * o['share']:.0f}%)" for o in r["ops"][:top])
        lines.append(f"| {ARCH_NAMES[r['arch']]} | {r['backend']} | {r['run_ms']:.0f} | {ops} |")
    return lines


def goals_table(res: dict) -> list[str]:
    rows = res.get("goals", [])
    if not rows:
        return []
    lines = ["| goal | target | measured | met | detail |", "|---|---|---:|---|---|"]
    for g in rows:
        met = "n/a" if g["met"] is None else ("yes" if g["met"] else "**no**")
        value = "—" if g["value"] is None else (f"{100 * g['value']:.1f}%" if "fraction" in g["id"] or "outside" in g["id"]
                                               else f"{g['value']:.2f}×")
        lines.append(f"| {g['id']} | {g['target']} | {value} | {met} | {g['detail']} |")
    return lines


def markdown(res: dict) -> str:
    """The full report: machine, tables and goals."""
    m = res["machine"]
    weights = "; ".join(f"{ARCH_NAMES[a]}: {w}" for a, w in res["exports"]["weights"].items())
    s = res["settings"]
    out = [f"Measured {res['created']} on **{m['cpu']}** ({m['logical_cpus']} logical CPUs; load average "
           f"{m['load_average_start'][0]} at start, {m.get('load_average_end', ['?'])[0]} at end), onnxruntime "
           f"{m['onnxruntime']}, OpenVINO {m.get('openvino') or 'not installed'}, PyTorch {m['torch'] or 'not installed'}, numpy {m['numpy']}. Weights: {weights}. "
           f"Timing: {s['warmup']} warm-up round(s), then at least {s['min_runs']} interleaved runs and "
           f"{s['min_time_s']} s per setting; median and p90.", ""]
    for title, table in (("Model only (network forward, inputs in memory)", models_table(res)),
                         ("GEMM limit, sampled in the same rounds", gemm_table(res)),
                         ("Engines and precisions (batch 1; speed-up and deviations against the onnxruntime fp32 "
                          "path: SOFI's custom op, the CTRL-C/MSCC export)", engines_table(res)),
                         ("End to end (`Calibrator.calibrate`, median ms per stage)", e2e_table(res)),
                         ("onnxruntime variants (batch 1; deviations against decomposed/all, fp32)", variants_table(res)),
                         ("Where the time goes (onnxruntime profiler, batch 1)", profile_table(res)),
                         ("Goals", goals_table(res))):
        if table:
            out += [f"**{title}**", "", *table, ""]
    paper = ", ".join(f"{ARCH_NAMES[a]} {v}" for a, v in res["paper_gpu_fps"].items())
    out.append(f"For context, the SOFI paper's figures (GPU, network only, batch 1): {paper} FPS.")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- chart

def _text(img, s, org, scale=0.45, color=(30, 30, 30), thick=1):
    cv2.putText(img, s, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)


def _fps_panel(img, res: dict, x0: int, y0: int, w: int, h: int) -> None:
    rows = res.get("models", [])
    top = max(res["settings"]["threads"])
    archs = [a for a in _archs(res) if _find(rows, arch=a)]
    batches = res["settings"]["batches"]
    _text(img, f"Model-only FPS ({top} thread{'s' * (top != 1)}), by model and backend", (x0, y0 - 12), 0.6, thick=2)
    bars = [(a, b, k) for a in archs for b in batches for k in BACKEND_ORDER
            if _find(rows, arch=a, backend=k, batch=b, threads=top)]
    if not bars:
        return
    vmax = max(_find(rows, arch=a, backend=k, batch=b, threads=top)["fps"] for a, b, k in bars) * 1.15
    label_w, bar_h, gap = 150, max(8, min(22, (h - 20) // max(len(bars) + 2 * len(archs) * len(batches), 1))), 4
    y = y0 + 6
    for a in archs:
        for b in batches:
            group = [(k, _find(rows, arch=a, backend=k, batch=b, threads=top)) for k in BACKEND_ORDER]
            group = [(k, r) for k, r in group if r]
            if not group:
                continue
            _text(img, f"{ARCH_NAMES[a]} b{b}", (x0, y + bar_h * len(group) / 2 + 5), 0.5, thick=1)
            for k, r in group:
                length = int((w - label_w - 70) * r["fps"] / vmax)
                cv2.rectangle(img, (x0 + label_w, y), (x0 + label_w + max(length, 1), y + bar_h - 1),
                              BACKEND_COLORS[k], -1)
                _text(img, f"{r['fps']:.2f}", (x0 + label_w + length + 5, y + bar_h - 5), 0.42)
                y += bar_h
            y += gap * 3
    ly = y0 + h - 10
    for i, k in enumerate(BACKEND_ORDER):
        lx = x0 + label_w + i * 170
        cv2.rectangle(img, (lx, ly - 10), (lx + 14, ly + 2), BACKEND_COLORS[k], -1)
        _text(img, k, (lx + 20, ly), 0.45)


def _stage_panel(img, res: dict, x0: int, y0: int, w: int, h: int) -> None:
    from .bench_e2e import STAGES

    rows = res.get("e2e", [])
    _text(img, "End-to-end calibrate, stage breakdown (ms, median)", (x0, y0 - 12), 0.6, thick=2)
    if not rows:
        return
    tmax = max(r["stage_sum_ms"] for r in rows) * 1.12
    label_w = 190
    bar_h = max(10, min(30, (h - 60) // max(len(rows), 1) - 8))
    y = y0 + 6
    for r in rows:
        _text(img, f"{ARCH_NAMES[r['arch']]} {r['image']}", (x0, y + bar_h - 8), 0.5)
        x = x0 + label_w
        for s in STAGES:
            seg = (w - label_w - 90) * r["stages"][s]["median_ms"] / tmax
            cv2.rectangle(img, (int(x), y), (int(x + max(seg, 1)), y + bar_h), STAGE_COLORS[s], -1)
            x += seg
        _text(img, f"{r['stage_sum_ms']:.0f} ({100 * r['outside_fraction']:.0f}% outside)", (x + 5, y + bar_h - 8), 0.42)
        y += bar_h + 8
    ly = y0 + h - 10
    for i, s in enumerate(STAGES):
        lx = x0 + label_w + i * 110
        cv2.rectangle(img, (lx, ly - 10), (lx + 14, ly + 2), STAGE_COLORS[s], -1)
        _text(img, s, (lx + 18, ly), 0.42)


def chart(res: dict, width: int = 1100) -> np.ndarray:
    """BGR image ``[H, width, 3]``: FPS bars by model and backend above the end-to-end stage breakdown."""
    n_fps = len(res.get("models", [])) // max(len(res["settings"]["threads"]), 1)
    h_fps = 70 + 22 * max(n_fps, 1) + 14 * len(_archs(res)) * len(res["settings"]["batches"])
    h_e2e = 90 + 38 * len(res.get("e2e", []))
    img = np.full((h_fps + h_e2e + 140, width, 3), 255, np.uint8)
    _fps_panel(img, res, 20, 40, width - 40, h_fps)
    _stage_panel(img, res, 20, h_fps + 90, width - 40, h_e2e)
    _text(img, f"{res['machine']['cpu']}, {res['created'][:10]}; random weights unless a checkpoint is named",
          (20, img.shape[0] - 12), 0.4, (110, 110, 110))
    return img


def write_outputs(res: dict, folder: Path, stem: str = "bench") -> dict[str, Path]:
    """``stem.json``, ``stem.md`` and ``stem.png`` in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"json": folder / f"{stem}.json", "md": folder / f"{stem}.md", "png": folder / f"{stem}.png"}
    # Each under a temporary name, then renamed: a symlink at a name was written through (a file outside
    # the folder overwritten), a FIFO hung the run, a killed run left half a file.
    replace_file(paths["json"], (json.dumps(res, indent=1) + "\n").encode())
    replace_file(paths["md"], markdown(res).encode())
    replace_file(paths["png"], encoded_image(paths["png"], chart(res)))
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Render a sofi-edge benchmark JSON as markdown and PNG")
    parser.add_argument("json")
    parser.add_argument("--md")
    parser.add_argument("--png")
    args = parser.parse_args(argv)
    res = json.loads(Path(args.json).read_text())
    text = markdown(res)
    if args.png and not save_image(args.png, chart(res)):     # first: a reader that leaves early loses nothing
        raise OSError(f"could not write {args.png}")
    if args.md:
        Path(args.md).write_text(text)
    else:
        try:
            print(text)
        except BrokenPipeError:                    # `... | head`: stop quietly, as Unix tools do
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 141
    return 0


if __name__ == "__main__":
    sys.exit(main())
