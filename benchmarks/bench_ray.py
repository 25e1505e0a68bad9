"""``calibrate --ray`` against the single-process CLI on this machine: images/s and where the time goes.

Same run, same images (``--n`` synthetic street scenes, JPEG, ``--size``), per
calibrator (the classical default, and an exported model: ``--model`` or a toy ONNX
graph with the exports' inputs and outputs):

* ``cli``: ``sofi-edge calibrate DIR --json`` in a subprocess (interpreter, imports and
  model load included: what a user waits for);
* ``ray-1``, ``ray-2``: ``calibrate_dataset`` with 1 and 2 actors of 1 thread in one local
  Ray session (``ray.init`` itself is timed apart, once); wall time of the call (actor start,
  model shipping, Parquet parts included) and the steady rate from the first to the last
  row batch;
* stages, in this process, one thread: decode (``load_bgr``), LSD (``detect_segments``) and
  the rest (the calibrator given the segments: vanishing points, or queries + network).

The per-image overhead of Ray is ``1/steady(ray-1) − Σ stages``: batching, the object store,
Arrow rows, the driver's writer. In local mode nothing crosses a network; the bytes per image
that would (the path in, the row out) are printed. On a shared machine the load is printed
too: read ratios, not absolute figures.

    python -m benchmarks.bench_ray [--n 96] [--size 640x480] [--model M.onnx] [--json out.json]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

from benchmarks.common import cpu_model  # noqa: E402
from runtime.collection.ray_calibrate import calibrate_dataset, source_tree_env  # noqa: E402
from runtime.evaluation.synth import JPEG_QUALITY, sample  # noqa: E402
from runtime.pipeline.image import load_bgr  # noqa: E402
from runtime.pipeline.lines import detect_segments, resolve_backend  # noqa: E402


def load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def make_images(folder: Path, n: int, width: int, height: int) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        p = folder / f"scene_{i:05d}.jpg"
        cv2.imwrite(str(p), sample(11, i, width, height).image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        paths.append(p)
    return paths


def time_cli(folder: Path, model: Path | None) -> float:
    args = [sys.executable, "-m", "runtime.cli", "calibrate", str(folder), "--json"]
    if model is not None:
        args += ["--model", str(model), "--threads", "1", "--provider", "cpu"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    res = subprocess.run(args, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         check=False)
    seconds = time.perf_counter() - t0
    if res.returncode not in (0, 1):   # it could not run (1: some inputs failed, which --ray reports alike)
        raise SystemExit(f"bench_ray: `sofi-edge calibrate` failed (exit {res.returncode}): "
                         f"{res.stderr.strip().splitlines()[-1] if res.stderr.strip() else 'no message'}")
    return seconds


def time_stages(paths: list[Path], model: Path | None) -> dict[str, float]:
    """Median seconds per image of decode, LSD and the rest, one thread, in this process."""
    from runtime.collection.worker import make_calibrator

    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    cal = make_calibrator(None if model is None else str(model), model, 1,
                          {} if model is None else {"providers": "cpu"})
    opened = time.perf_counter() - t0
    backend = resolve_backend("auto")
    decode, lsd, rest = [], [], []
    for p in paths:
        t0 = time.perf_counter()
        bgr = load_bgr(p)
        t1 = time.perf_counter()
        segs = detect_segments(bgr, backend)
        t2 = time.perf_counter()
        try:
            cal.calibrate(bgr, segs)
        except Exception:  # noqa: BLE001 — a failed image costs its time too
            pass
        t3 = time.perf_counter()
        decode.append(t1 - t0)
        lsd.append(t2 - t1)
        rest.append(t3 - t2)
    return {"decode": statistics.median(decode), "lsd": statistics.median(lsd), "rest": statistics.median(rest),
            "open": opened}


def time_ray(folder: Path, model: Path | None, actors: int, out: Path, batch_size: int) -> dict[str, float]:
    shutil.rmtree(out, ignore_errors=True)
    marks: list[tuple[float, int]] = []
    t0 = time.perf_counter()
    summary = calibrate_dataset([folder], model, out=out, actors=actors, threads_per_actor=1, batch_size=batch_size,
                                options={} if model is None else {"providers": "cpu"}, progress=False,
                                on_batch=lambda s: marks.append((time.perf_counter(), s.computed)))
    wall = time.perf_counter() - t0
    (t_first, n_first), (t_last, n_last) = marks[0], marks[-1]
    steady = (n_last - n_first) / (t_last - t_first) if t_last > t_first else float("nan")
    row_bytes = sum(p.stat().st_size for p in summary.parts) / max(1, summary.computed)
    return {"wall": wall, "rows": summary.computed, "steady": steady, "first_row_s": t_first - t0,
            "row_bytes": row_bytes}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=96, help="images (default 96)")
    ap.add_argument("--size", default="640x480", help="WxH (default 640x480)")
    ap.add_argument("--model", type=Path, help="an exported model (default: a toy graph with the exports' I/O)")
    ap.add_argument("--model-n", type=int, help="images for the model runs (default --n)")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--only", choices=("classical", "model"), nargs="+", default=["classical", "model"])
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))

    import ray

    work = Path(tempfile.mkdtemp(prefix="bench_ray_"))
    try:
        print(f"CPU: {cpu_model()} ({os.cpu_count()} cores); load average at start {load()}")
        paths = make_images(work / "images", args.n, width, height)
        model = args.model
        if model is None and "model" in args.only:
            from tests.support.runtime_models import toy_model   # the toy ONNX model (source checkout)
            model = toy_model(work / "toy.onnx", "ctrlc")
        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env=source_tree_env())
        init_s = time.perf_counter() - t0
        print(f"ray.init (local, 2 CPUs): {init_s:.1f} s, once per session")
        warm = work / "warm"
        warm.mkdir()
        for p in paths[:4]:
            os.link(p, warm / p.name)
        t0 = time.perf_counter()
        time_ray(warm, None, 2, work / "warm.parquet", args.batch_size)     # worker processes start, imports
        print(f"first Ray Data execution of the session (4 images, discarded): {time.perf_counter() - t0:.1f} s\n")
        results = {"cpu": cpu_model(), "ray_init_s": init_s, "n": args.n, "size": args.size, "runs": {}}
        for kind in args.only:
            m = None if kind == "classical" else model
            n = args.n if kind == "classical" else (args.model_n or args.n)
            folder = work / f"images_{kind}"
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir()
            for p in paths[:n]:
                os.link(p, folder / p.name)
            label = "classical" if m is None else f"model {Path(m).name}"
            stages = time_stages(paths[:min(n, 16)], m)
            per_image = stages["decode"] + stages["lsd"] + stages["rest"]
            cli_s = time_cli(folder, m)
            ray1 = time_ray(folder, m, 1, work / "r1.parquet", args.batch_size)
            ray2 = time_ray(folder, m, 2, work / "r2.parquet", args.batch_size)
            results["runs"][kind] = {"n": n, "stages_s": stages, "cli_s": cli_s, "ray1": ray1, "ray2": ray2,
                                     "load": load()}
            print(f"== {label}: {n} images {args.size}, load average now {load()}")
            print(f"  stages per image (1 thread, in process): decode {stages['decode'] * 1e3:.1f} ms, "
                  f"LSD {stages['lsd'] * 1e3:.1f} ms, rest {stages['rest'] * 1e3:.1f} ms = {per_image * 1e3:.1f} ms "
                  f"→ {1 / per_image:.1f} images/s of pure work per core; opening the calibrator {stages['open']:.2f} s")
            print(f"  {'run':<8} {'wall s':>7} {'images/s':>9} {'steady/s':>9} {'vs cli':>7}")
            print(f"  {'cli':<8} {cli_s:7.2f} {n / cli_s:9.2f} {'':>9} {1.0:7.2f}")
            for name, r in (("ray-1", ray1), ("ray-2", ray2)):
                print(f"  {name:<8} {r['wall']:7.2f} {n / r['wall']:9.2f} {r['steady']:9.2f} "
                      f"{cli_s / r['wall']:7.2f}")
            overhead = 1 / ray1["steady"] - per_image
            print(f"  Ray overhead per image (1 actor, steady): {overhead * 1e3:+.1f} ms "
                  f"({overhead / per_image:+.0%} of the work); fixed cost before the first rows: "
                  f"{ray1['first_row_s']:.1f} s (actor start, model load{', shipping' if m else ''}); "
                  f"2 actors / 1 actor steady: {ray2['steady'] / ray1['steady']:.2f}×")
            print(f"  data per image: the path in (~{len(str(paths[0]))} B), a row out (~{ray1['row_bytes']:.0f} B "
                  "of Parquet); nothing crosses a network in local mode\n")
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
        ray.shutdown()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
