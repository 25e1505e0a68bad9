"""Model-only latency: PyTorch eager vs onnxruntime vs OpenVINO (decomposed, custom op), batch × threads.

The network alone, inputs ready in memory — what the papers' FPS measure
(sofi.md §7). For each arch, thread count and batch, every backend is timed
interleaved (one call of each per round), so the ratios are side by side.

    sofi-edge bench --only models [--arch sofi] [--runs 5] [--threads 1 2] [--batches 1 4]
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import gemm
from .common import Budget, Stats, fps, measure_interleaved, ort_session, session_runner, torch_module

TORCH, DECOMPOSED, CUSTOM = "pytorch", "ort-decomposed", "ort-custom"
OV_DECOMPOSED, OV_CUSTOM = "ov-decomposed", "ov-custom"        # OpenVINO f32 on the same two exports
BACKENDS: tuple[str, ...] = (TORCH, DECOMPOSED, CUSTOM, OV_DECOMPOSED, OV_CUSTOM)
OPENVINO_BACKENDS: tuple[str, ...] = (OV_DECOMPOSED, OV_CUSTOM)


def torch_model(arch: str, checkpoint: str | Path | None = None):
    """The eval-mode PyTorch model with the export's weights (seed 0 random init, or the checkpoint)."""
    from export.onnx_export import prepare_model

    return prepare_model(arch, checkpoint, msda="grid_sample")


def torch_runner(model, inputs: tuple[str, ...], feeds: dict[str, np.ndarray]) -> Callable[[], object]:
    """A callable running the PyTorch model under ``no_grad`` (as the official benchmark does)."""
    torch = torch_module()
    args = tuple(torch.from_numpy(feeds[k]) for k in inputs)

    def run():
        with torch.no_grad():
            return model(*args)
    return run


def model_row(arch: str, backend: str, batch: int, threads: int, stats: Stats, gflop_per_image: float | None,
              peak: float | None) -> dict:
    """One result row: latency, FPS and, with FLOPs and the GEMM limit, GFLOP/s and the fraction of it."""
    row = {"arch": arch, "backend": backend, "batch": batch, "threads": threads, **stats.to_dict(),
           "fps": round(fps(stats, batch), 4)}
    if gflop_per_image is not None:
        achieved = gflop_per_image * batch / (stats.median_ms / 1e3)
        row["gflops_per_s"] = round(achieved, 3)
        if peak:
            row["peak_fraction"] = round(achieved / peak, 4)
    return row


def bench_arch(arch: str, models: dict[str, Path], cases, budget: Budget, threads: list[int], batches: list[int],
               torch_net=None, gflop_per_image: float | None = None, fallback_peaks: dict[int, float] | None = None,
               log=print) -> tuple[list[dict], list[dict]]:
    """Model rows and GEMM-limit rows for one arch.

    ``models``: backend → ONNX path (``ov-*`` backends run on OpenVINO f32); ``torch_net``: the PyTorch model or None. Each
    (threads, batch) group times the backends and the GEMM probes interleaved; the
    models' ``peak_fraction`` is against that group's numpy GEMM median (or
    ``fallback_peaks[threads]`` where numpy's BLAS threads cannot be set).
    """
    from .inputs import batch_feeds

    rows, refs = [], []
    for t in threads:
        if torch_net is not None:
            torch_module().set_num_threads(t)
        from .bench_engines import engine_runner, ov_engine

        sessions = {name: ort_session(path, t) for name, path in models.items() if name not in OPENVINO_BACKENDS}
        engines = {name: ov_engine(path, t) for name, path in models.items() if name in OPENVINO_BACKENDS}
        probes = gemm.reference_callables(t)
        first = next(iter(sessions.values()), None)
        names = (tuple(i.name for i in first.get_inputs()) if first is not None      # the arch's input order
                 else tuple(next(iter(engines.values())).input_names))
        for b in batches:
            feeds = batch_feeds(cases, b)
            fns = {}
            if torch_net is not None:
                fns[TORCH] = torch_runner(torch_net, names, feeds)
            fns.update({name: session_runner(s, feeds) for name, s in sessions.items()})
            fns.update({name: engine_runner(e, feeds) for name, e in engines.items()})
            fns.update(probes)
            stats = measure_interleaved(fns, budget)
            limits = {name: gemm.gemm_flops() / (stats[name].median_ms / 1e3) / 1e9 for name in probes}
            peak = limits.get(gemm.NUMPY) or (fallback_peaks or {}).get(t)
            for name, st in stats.items():
                if name in probes:
                    refs.append({"arch": arch, "backend": name, "batch": b, "threads": t, **st.to_dict(),
                                 "gflops_per_s": round(limits[name], 3)})
                else:
                    rows.append(model_row(arch, name, b, t, st, gflop_per_image, peak))
            log(f"  {arch} b{b} t{t}: " + ", ".join(f"{n} {stats[n].median_ms:.0f} ms" for n in fns if n not in probes)
                + "; GEMM " + ", ".join(f"{n[5:]} {v:.0f} GFLOP/s" for n, v in limits.items()))
        del sessions, engines
    return rows, refs
