"""The GPU check behind ``benchmarks/gpu_check.sh``: CUDA kernel tests, fixture parity and timings, one table.

1. ``sofi_edge::MSDeformAttn`` on ``CUDAExecutionProvider`` against the CPU kernel (≤ 1e-5) on
   several shapes, with the node's placement read from onnxruntime's profile (a silent CPU
   fallback would make the comparison meaningless).
2. The three models exported from the official fixture weights (SOFI in both MSDA modes)
   reproduce the official outputs on CUDA (≤ 1e-4).
3. Network-only latency at batch 1 and 8: SOFI's CUDA kernel against its GridSample
   decomposition, CTRL-C and MSCC, each with SkipLayerNormFusion on (the runtime's CUDA
   default) and off, timed interleaved.

``--cpu-dry-run`` runs the same steps on the CPU provider with tiny counts (to check the
logic on a machine without a GPU; its timings mean nothing). ``--deadline`` (Unix time)
skips the remaining timing groups when reached, so the whole check stays bounded.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))       # run as a script from a bare checkout (tests.support, benchmarks)

CUDA, CPU = "CUDAExecutionProvider", "CPUExecutionProvider"
OP_TOL, FIXTURE_TOL = 1e-5, 1e-4
PAPER_GPU_FPS = {"ctrlc": 22.6, "mscc": 18.0, "sofi": 21.6}
GOAL_SOFI_B1_FPS = 100.0
# (N, Lq, M, D, level shapes, P): SOFI's encoder and decoder sizes, plus odd shapes and the generic-D path.
OP_CASES = {
    "sofi_encoder": (1, 5376, 8, 32, [(64, 64), (32, 32), (16, 16)], 4),
    "sofi_decoder_b2": (2, 515, 8, 32, [(64, 64), (32, 32), (16, 16)], 4),
    "batch3_nonsquare": (3, 11, 2, 5, [(3, 7), (6, 2), (1, 1)], 3),
    "d64_many_points": (1, 300, 4, 64, [(20, 12), (7, 9)], 8),
}
FIXTURE_CASES = [("sofi", "street", "custom"), ("sofi", "street", "grid_sample"),
                 ("ctrlc", "mosaic", "grid_sample"), ("mscc", "street", "grid_sample")]


def providers_for(device: str) -> list:
    return [CUDA, CPU] if device == "cuda" else [CPU]


def session(model, device: str, *, fusion: bool | None = None, profile: Path | None = None, threads: int = 0):
    """An onnxruntime session with the MSDeformAttn library on ``device``; ``fusion`` False turns
    SkipLayerNormFusion off (None: the runtime's own choice for the device)."""
    import onnxruntime as ort

    from custom_ops import msda as custom_ops
    from runtime.pipeline.session import disabled_optimizers

    so = ort.SessionOptions()
    so.log_severity_level = 3
    if threads:
        so.intra_op_num_threads = threads
    custom_ops.register(so)
    if profile is not None:
        so.enable_profiling = True
        so.profile_file_prefix = str(profile)
    providers = providers_for(device)
    disabled = disabled_optimizers(providers)
    if fusion is False:
        disabled = sorted(set(disabled) | {"SkipLayerNormFusion"})
    elif fusion is True:
        disabled = [d for d in disabled if d != "SkipLayerNormFusion"]
    sess = ort.InferenceSession(model if isinstance(model, bytes) else str(model), so, providers=providers,
                                disabled_optimizers=disabled)
    if device == "cuda" and sess.get_providers()[0] != CUDA:
        raise RuntimeError(f"onnxruntime did not take CUDA (providers {sess.get_providers()}); check the "
                           "CUDA/cuDNN libraries (onnxruntime-gpu[cuda,cudnn]) and the driver")
    return sess


def node_providers(sess, op_type: str) -> set[str]:
    """The providers that ran nodes of ``op_type``, from the session's profile (ends profiling)."""
    trace = json.loads(Path(sess.end_profiling()).read_text())
    return {e["args"].get("provider", "?") for e in trace
            if e.get("cat") == "Node" and e.get("args", {}).get("op_name") == op_type}


def op_case(seed: int, N: int, Lq: int, M: int, D: int, shapes, P: int) -> dict[str, np.ndarray]:
    """Random MSDeformAttn inputs; a fifth of the points outside the maps (the zero-padding path)."""
    from custom_ops.msda.graphs import level_table

    rng = np.random.default_rng(seed)
    table, starts = level_table(shapes)
    S, L = int(table.prod(axis=1).sum()), len(shapes)
    loc = rng.uniform(-0.1, 1.1, (N, Lq, M, L, P, 2)).astype(np.float32)
    attn = rng.uniform(0, 1, (N, Lq, M, L, P)).astype(np.float32)
    attn /= attn.sum(axis=(3, 4), keepdims=True)
    return {"value": rng.standard_normal((N, S, M, D)).astype(np.float32), "spatial_shapes": table,
            "level_start_index": starts, "sampling_locations": loc, "attention_weights": attn}


def check_op(device: str, workdir: Path) -> list[dict]:
    """Step 1: each OP_CASES shape on ``device`` against the CPU kernel."""
    from custom_ops.msda.graphs import msda_model

    rows = []
    for i, (name, (N, Lq, M, D, shapes, P)) in enumerate(OP_CASES.items()):
        inputs = op_case(i, N, Lq, M, D, shapes, P)
        model = msda_model(M, D, len(shapes), P)
        gpu = session(model, device, profile=workdir / f"op_{name}")
        got = gpu.run(None, inputs)[0]
        where = node_providers(gpu, "MSDeformAttn")
        want = session(model, "cpu").run(None, inputs)[0]
        diff = float(np.abs(got - want).max())
        want_provider = CUDA if device == "cuda" else CPU
        rows.append({"case": name, "max_abs_diff": diff, "ran_on": sorted(where),
                     "ok": diff <= OP_TOL and where == {want_provider}})
    return rows


def exports(workdir: Path, cache: Path | None) -> dict[tuple[str, str], Path]:
    """(arch, msda mode) → ONNX file with the fixture case's weights and aux outputs (exported once, cached)."""
    from tests.support.official_fixtures import load_case, save_official_checkpoint

    folder = cache or workdir
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for arch, case_name, mode in FIXTURE_CASES:
        path = folder / f"{arch}_{mode}_{case_name}.onnx"
        if not path.is_file():
            from export import export_onnx

            seed = int(load_case(arch, case_name)["weights_seed"])
            ckpt = save_official_checkpoint(arch, seed, workdir / f"{arch}_{seed}.pth")
            tmp = path.with_name(f".{path.name}.tmp.onnx")
            export_onnx(arch, tmp, checkpoint=ckpt, msda=mode, aux=True, verify=False)
            tmp.replace(path)
        out[(arch, mode)] = path
    return out


def check_fixtures(device: str, models: dict, workdir: Path) -> list[dict]:
    """Step 2: the official outputs from each export on ``device``."""
    from tests.support.official_fixtures import expected_outputs, load_case, model_inputs

    rows = []
    for arch, case_name, mode in FIXTURE_CASES:
        case = load_case(arch, case_name)
        sess = session(models[(arch, mode)], device, profile=workdir / f"fx_{arch}_{mode}")
        got = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, model_inputs(arch, case))))
        where = node_providers(sess, "MSDeformAttn") if mode == "custom" else set()
        want = expected_outputs(case)
        diff = max(float(np.abs(got[k] - v).max()) for k, v in want.items())
        ok = diff <= FIXTURE_TOL and (mode != "custom" or where == {CUDA if device == "cuda" else CPU})
        rows.append({"arch": arch, "case": case_name, "msda": mode, "max_abs_diff": diff,
                     "msda_ran_on": sorted(where), "ok": ok})
    return rows


def batched(arch: str, batch: int) -> dict[str, np.ndarray]:
    from tests.support.official_fixtures import load_case, model_inputs

    case_name = next(c for a, c, _ in FIXTURE_CASES if a == arch)
    one = model_inputs(arch, load_case(arch, case_name))
    return {k: np.ascontiguousarray(np.repeat(v, batch, axis=0)) for k, v in one.items()}


def time_models(device: str, models: dict, batches: list[int], runs: int, warmup: int,
                deadline: float | None) -> list[dict]:
    """Step 3: per (batch, arch), the exports × SkipLayerNormFusion on/off, interleaved."""
    from benchmarks.common import Budget, measure_interleaved

    budget = Budget(warmup=warmup, min_runs=runs, min_time=0.0, max_runs=runs)
    rows = []
    for batch in batches:
        for arch in ("sofi", "ctrlc", "mscc"):
            label = f"{arch} b{batch}"
            if deadline is not None and time.time() > deadline:
                rows.append({"arch": arch, "batch": batch, "skipped": "time budget reached"})
                continue
            feeds = batched(arch, batch)
            fns, keep = {}, []
            for (a, mode), path in models.items():
                if a != arch:
                    continue
                for fusion in (True, False):
                    sess = session(path, device, fusion=fusion)
                    keep.append(sess)
                    names = [i.name for i in sess.get_inputs()]
                    chosen = {n: feeds[n] for n in names}
                    fns[(mode, fusion)] = (lambda s=sess, f=chosen: s.run(None, f))
            stats = measure_interleaved(fns, budget)
            for (mode, fusion), st in stats.items():
                rows.append({"arch": arch, "msda": mode, "batch": batch, "skip_layer_norm_fusion": fusion,
                             "median_ms": round(st.median_ms, 3), "p90_ms": round(st.p90_ms, 3),
                             "fps": round(batch / (st.median_ms / 1e3), 2), "runs": st.runs})
            print(f"  timed {label}: " + ", ".join(f"{m}/{'sln' if f else 'no-sln'} {s.median_ms:.1f} ms"
                                                  for (m, f), s in stats.items()), file=sys.stderr, flush=True)
            del keep
    return rows


def table(res: dict) -> str:
    """The one table: op checks, fixture parity, timings (with the CUDA kernel / GridSample ratio)."""
    out = [f"sofi-edge GPU check on {res['device_name']} ({res['mode']}), onnxruntime {res['onnxruntime']}", "",
           "| check | case | max abs diff | ran on | result |", "|---|---|---:|---|---|"]
    for r in res["op"]:
        out.append(f"| MSDeformAttn vs CPU kernel (≤ {OP_TOL:g}) | {r['case']} | {r['max_abs_diff']:.2e} | "
                   f"{', '.join(r['ran_on'])} | {'ok' if r['ok'] else 'FAIL'} |")
    for r in res["fixtures"]:
        out.append(f"| official fixtures (≤ {FIXTURE_TOL:g}) | {r['arch']} {r['case']} {r['msda']} | "
                   f"{r['max_abs_diff']:.2e} | {', '.join(r['msda_ran_on']) or '—'} | {'ok' if r['ok'] else 'FAIL'} |")
    out += ["", "| model | MSDA | batch | SkipLayerNorm fusion | median ms | p90 ms | FPS | vs GridSample |",
            "|---|---|---:|---|---:|---:|---:|---:|"]
    timed = [r for r in res["timing"] if "skipped" not in r]
    for r in timed:
        ratio = "—"
        if r["msda"] == "custom":
            ref = next((g for g in timed if g["arch"] == r["arch"] and g["msda"] == "grid_sample"
                        and g["batch"] == r["batch"] and g["skip_layer_norm_fusion"] == r["skip_layer_norm_fusion"]), None)
            ratio = "—" if ref is None else f"{ref['median_ms'] / r['median_ms']:.2f}×"
        out.append(f"| {r['arch']} | {r['msda']} | {r['batch']} | {'on' if r['skip_layer_norm_fusion'] else 'off'} | "
                   f"{r['median_ms']:.2f} | {r['p90_ms']:.2f} | {r['fps']:.1f} | {ratio} |")
    for r in res["timing"]:
        if "skipped" in r:
            out.append(f"| {r['arch']} | — | {r['batch']} | — | skipped: {r['skipped']} | | | |")
    sofi = [r for r in timed if r["arch"] == "sofi" and r["batch"] == 1]
    if sofi:
        best = max(sofi, key=lambda r: r["fps"])
        out += ["", f"SOFI batch 1 best: {best['fps']:.1f} FPS ({best['msda']}, SkipLayerNorm fusion "
                    f"{'on' if best['skip_layer_norm_fusion'] else 'off'}); goal >= {GOAL_SOFI_B1_FPS:g} FPS: "
                    f"{'met' if best['fps'] >= GOAL_SOFI_B1_FPS else 'missed'}. Paper (RTX A5500): "
                    + ", ".join(f"{a} {v} FPS" for a, v in PAPER_GPU_FPS.items())]
    out.append(f"all checks {'passed' if res['passed'] else 'FAILED'}; {res['seconds']:.0f} s")
    return "\n".join(out)


def device_name(device: str) -> str:
    if device != "cuda":
        from benchmarks.common import cpu_model
        return cpu_model() + " (CPU dry run)"
    import subprocess

    proc = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"],
                          capture_output=True, text=True)
    return proc.stdout.strip().replace("\n", "; ") or "unknown NVIDIA GPU"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpu-dry-run", action="store_true", help="CPU provider, tiny counts: checks the logic only")
    parser.add_argument("--exports", type=Path, help="folder to cache the fixture-weight exports in (reused)")
    parser.add_argument("--out", type=Path, default=Path("gpu_check.json"))
    parser.add_argument("--deadline", type=float, help="Unix time after which timing groups are skipped")
    args = parser.parse_args(argv)
    import onnxruntime as ort

    start = time.time()
    device = "cpu" if args.cpu_dry_run else "cuda"
    if hasattr(ort, "preload_dlls") and device == "cuda":
        ort.preload_dlls()          # the CUDA/cuDNN wheels' libraries, where onnxruntime-gpu[cuda,cudnn] put them
    if device == "cuda" and CUDA not in ort.get_available_providers():
        print(f"error: this onnxruntime ({ort.__version__}) has no {CUDA}; install onnxruntime-gpu", file=sys.stderr)
        return 2
    batches, runs, warmup = ([1, 2], 1, 0) if args.cpu_dry_run else ([1, 8], 20, 3)
    res = {"mode": "cpu dry run" if args.cpu_dry_run else "cuda", "device_name": device_name(device),
           "onnxruntime": ort.__version__}
    with tempfile.TemporaryDirectory(prefix="sofi-edge-gpu-") as tmp:
        work = Path(tmp)
        print("step 1: MSDeformAttn kernel against the CPU kernel", file=sys.stderr, flush=True)
        res["op"] = check_op(device, work)
        print("step 2: exports of the fixture weights and official parity", file=sys.stderr, flush=True)
        models = exports(work, args.exports)
        res["fixtures"] = check_fixtures(device, models, work)
        print("step 3: timing", file=sys.stderr, flush=True)
        res["timing"] = time_models(device, models, batches, runs, warmup, args.deadline)
    res["passed"] = all(r["ok"] for r in res["op"] + res["fixtures"])
    res["seconds"] = time.time() - start
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(table(res))
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
