"""``sofi-edge bench``: PyTorch vs onnxruntime exports, FLOPs against the GEMM limit, end to end, variants.

Contributed to ``sofi-edge`` by this package (entry point ``bench``); this module only
parses arguments and imports the suite on use, so ``sofi-edge --help`` never loads
torch. The PyTorch column appears only when torch is importable.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from runtime.archs import ARCHS
from runtime.constants import DEFAULT_OPSET
from runtime.cli.common import add_engine_flag, error_exit
from runtime.errors import SofiEdgeError

from benchmarks import PARTS

RESULTS = Path(__file__).resolve().parent / "results"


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
    p.add_argument("--min-time", type=float, default=2.0,
                   help="minimum seconds of timed rounds per setting, sized from the last warm-up round "
                        "(with --warmup 0 there is none to size from: --runs rounds exactly)")
    p.add_argument("--max-runs", type=int, default=50)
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


def run(args: argparse.Namespace) -> int:
    try:
        suite, report = _benchmarks()
        from benchmarks.common import Budget

        if min(args.threads) < 1 or min(args.batches) < 1 or args.runs < 1 or args.warmup < 0:
            raise SofiEdgeError("--threads, --batches and --runs must be >= 1 and --warmup >= 0.")
        import importlib.util

        if importlib.util.find_spec("onnx") is None:   # FLOPs and GEMM limits read the graphs, even cached ones
            raise SofiEdgeError("bench reads the models' graphs with the onnx package, which is not installed: "
                                "pip install 'sofi-edge[export]' (or onnx==1.23.2 alone, to time cached exports).")
        opts = suite.Options(
            archs=tuple(args.arch), threads=tuple(args.threads), batches=tuple(args.batches),
            budget=Budget(args.warmup, args.runs, args.min_time, max(args.max_runs, args.runs)),
            parts=tuple(args.only), cache=Path(args.cache) if args.cache else None,
            checkpoints=dict(args.checkpoint), opset=args.opset,
            fixtures=Path(args.fixtures) if args.fixtures else None, use_torch=args.use_torch,
            engine=args.engine)
        log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr, flush=True))
        results = suite.run_suite(opts, log)
        paths = report.write_outputs(results, Path(args.out))
    except SofiEdgeError as exc:
        return error_exit("sofi-edge bench", exc)
    print(report.markdown(results))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
