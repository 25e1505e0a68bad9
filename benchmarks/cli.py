"""``sofi-edge bench``: PyTorch vs onnxruntime exports, FLOPs against the GEMM limit, end to end, variants.

Contributed to ``sofi-edge`` by this package (entry point ``bench``); this module only
parses arguments and imports the suite on use, so ``sofi-edge --help`` never loads
torch. The PyTorch column appears only when torch is importable.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from runtime.archs import ARCHS
from runtime.constants import DEFAULT_OPSET
from runtime.cli.common import add_engine_flag, error_exit
from runtime.errors import SofiEdgeError

from benchmarks import PARTS

RESULTS = Path(__file__).resolve().parent / "results"
DEFAULT_MIN_TIME = 2.0        # s of timed rounds per setting
DEFAULT_MAX_RUNS = 50


def _benchmarks():
    """The suite and the report writer, imported on use (they load onnxruntime and, when asked, torch)."""
    import benchmarks.report as report
    import benchmarks.suite as suite
    return suite, report


def _checkpoint(text: str) -> tuple[str, Path]:
    arch, sep, path = text.partition("=")
    if not sep or arch not in ARCHS:
        raise argparse.ArgumentTypeError(f"expected ARCH=PATH with ARCH one of {', '.join(ARCHS)}, got {text!r}")
    return arch, Path(path)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark PyTorch vs onnxruntime exports on this machine",
                       description="Model-only latency and FPS (PyTorch eager, ONNX decomposed, custom op), FLOPs "
                                   "against this machine's GEMM limit, end-to-end stage timing and onnxruntime "
                                   "variants; writes JSON, markdown and a PNG chart.")
    p.add_argument("--arch", nargs="+", choices=ARCHS, default=list(ARCHS))
    p.add_argument("--threads", nargs="+", type=int, default=[1, 2], help="intra-op thread counts (default 1 2)")
    p.add_argument("--batches", nargs="+", type=int, default=[1, 4], help="batch sizes (default 1 4)")
    p.add_argument("--runs", type=int, default=5, help="minimum timed runs per setting (default 5)")
    p.add_argument("--warmup", type=int, default=1, help="discarded warm-up rounds (default 1)")
    p.add_argument("--min-time", type=float, default=None,
                   help=f"minimum seconds of timed rounds per setting, sized from the last warm-up round (default "
                        f"{DEFAULT_MIN_TIME:g}; needs --warmup >= 1: with none to size from, --runs rounds exactly)")
    p.add_argument("--max-runs", type=int, default=None,
                   help=f"at most this many timed rounds (default {DEFAULT_MAX_RUNS}, or --runs when that is more)")
    p.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS), help="parts to run (default all)")
    p.add_argument("--checkpoint", action="append", type=_checkpoint, default=[], metavar="ARCH=PATH",
                   help="real weights for ARCH (default: random init, good for speed only)")
    p.add_argument("--no-torch", dest="use_torch", action="store_false", help="leave out the PyTorch column")
    p.add_argument("--cache", help="folder for exported models (default $SOFI_EDGE_CACHE/bench or "
                                   "~/.cache/sofi-edge/bench)")
    p.add_argument("--out", default=str(RESULTS), help="folder for bench.json/.md/.png")
    p.add_argument("--fixtures", help="folder of the official fixture cases (default tests/fixtures/official in the checkout)")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_engine_flag(p, "auto: onnxruntime and OpenVINO columns (OpenVINO where installed; the e2e part uses "
                           "the Calibrator's auto rule); onnxruntime or openvino: that engine's columns only")
    p.set_defaults(func=run)


def _refused(args: argparse.Namespace) -> str | None:
    """Why the options cannot run as given (checked before any export or timing), or None: contradicting
    ones are refused rather than one of them silently winning."""
    from runtime.pipeline.files import unwritable_folder
    from runtime.pipeline.limits import check_threads

    if min(args.threads) < 1 or min(args.batches) < 1 or args.runs < 1 or args.warmup < 0:
        return "--threads, --batches and --runs must be >= 1 and --warmup >= 0"
    for n in args.threads:
        check_threads(n)                                # InvalidOptionError: at most 4 per CPU, as calibrate
    if args.max_runs is not None and args.max_runs < args.runs:
        return f"--max-runs {args.max_runs} is below --runs {args.runs}; raise it or lower --runs"
    if args.min_time is not None:
        if not (math.isfinite(args.min_time) and args.min_time >= 0):
            return f"--min-time must be a finite number of seconds >= 0, got {args.min_time:g}"
        if args.warmup == 0 and args.min_time > 0:
            return ("--min-time sizes the timed rounds from the last warm-up round, and --warmup 0 runs none "
                    "(--runs rounds are timed exactly)")
    archs = [arch for arch, _ in args.checkpoint]
    if twice := sorted({a for a in archs if archs.count(a) > 1}):
        return f"--checkpoint names {', '.join(twice)} more than once; which weights are meant?"
    if unused := [a for a in archs if a not in args.arch]:
        return f"--checkpoint {unused[0]}=... is for an arch this run leaves out (--arch {' '.join(args.arch)})"
    for arch, path in args.checkpoint:
        if not path.is_file():                      # a FIFO hung the run's checksum; a folder raised a traceback
            what = "no such file" if not path.exists() else "not a regular file"
            return f"--checkpoint {arch}={path}: {what}; name a .pth or .npz checkpoint"
    if args.fixtures is not None and not Path(args.fixtures).is_dir():
        return f"--fixtures {args.fixtures}: no such folder (leave it out for the checkout's, or synthetic scenes)"
    return unwritable_folder(Path(args.out)) or (unwritable_folder(Path(args.cache), "--cache") if args.cache else None)


def run(args: argparse.Namespace) -> int:
    try:
        suite, report = _benchmarks()
        from benchmarks.common import Budget

        if (why := _refused(args)) is not None:
            return error_exit("sofi-edge bench", why)
        import importlib.util

        if importlib.util.find_spec("onnx") is None:   # FLOPs and GEMM limits read the graphs, even cached ones
            raise SofiEdgeError("bench reads the models' graphs with the onnx package, which is not installed: "
                                "pip install 'sofi-edge[export]' (or onnx==1.23.2 alone, to time cached exports).")
        opts = suite.Options(
            archs=tuple(args.arch), threads=tuple(args.threads), batches=tuple(args.batches),
            budget=Budget(args.warmup, args.runs, DEFAULT_MIN_TIME if args.min_time is None else args.min_time,
                          max(DEFAULT_MAX_RUNS, args.runs) if args.max_runs is None else args.max_runs),
            parts=tuple(args.only), cache=Path(args.cache) if args.cache else None,
            checkpoints=dict(args.checkpoint), opset=args.opset,
            fixtures=Path(args.fixtures) if args.fixtures else None, use_torch=args.use_torch,
            engine=args.engine)
        log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
        results = suite.run_suite(opts, log)
    except SofiEdgeError as exc:
        return error_exit("sofi-edge bench", exc)
    try:
        paths = report.write_outputs(results, Path(args.out))
    except OSError as exc:                              # the results cannot be written (a full disk, a folder)
        return error_exit("sofi-edge bench", f"cannot write the results into --out {args.out} ({exc})")
    print(report.markdown(results))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
