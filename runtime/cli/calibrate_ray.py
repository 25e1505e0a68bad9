"""``sofi-edge calibrate … --ray [ADDRESS] --out results.parquet``: the collection path on a Ray cluster.

Without ``--ray`` nothing here runs and ``calibrate`` is the single-process command.
Rows go to the ``--out`` folder (see ``runtime.collection.results``); progress and the
summary go to stderr. Exit status: 0 all inputs calibrated, 1 some failed (or were left
without a row after repeated worker failures), 2 the run could not start.
"""
from __future__ import annotations

import argparse
import logging
import sys

from runtime.cli.common import classical_options, error_exit, protocol, selection
from runtime.errors import SofiEdgeError
from runtime.pipeline.sources import is_utf8, printable

PROG = "sofi-edge calibrate"
# Single-process options that have no meaning for a --ray run (rows go to --out, one per image).
_NOT_WITH_RAY = {"json": "--json (rows go to --out; read them with pandas/pyarrow)", "draw": "--draw",
                 "threads": "--threads (use --threads-per-actor)"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``--ray`` options of ``sofi-edge calibrate``."""
    g = p.add_argument_group("collection runs on Ray (pip install 'sofi-edge[ray]')")
    g.add_argument("--ray", nargs="?", const="default", default=None, metavar="ADDRESS",
                   help="calibrate on Ray: no value = RAY_ADDRESS or a cluster started on this machine, else a "
                        "new local one; 'local' = a new local instance; 'auto' = a running cluster; or host:port")
    g.add_argument("--out", metavar="RESULTS.parquet",
                   help="with --ray: output folder of part files (*.parquet or *.jsonl); rerunning resumes it")
    g.add_argument("--actors", type=int, metavar="N", help="calibrator actors (default: cluster CPUs // T)")
    g.add_argument("--threads-per-actor", type=int, default=None, metavar="T",
                   help="CPUs each actor reserves and gives to onnxruntime/OpenCV (default 1)")
    g.add_argument("--batch-size", type=int, metavar="B", help="images per model call (default: the model's fixed "
                                                               "batch, else 8)")
    g.add_argument("--gpus-per-actor", type=float, default=None, metavar="G",
                   help="GPUs each actor reserves (default 0)")
    g.add_argument("--ship-model", action=argparse.BooleanOptionalAction, default=None,
                   help="send the model file to the workers through Ray's object store (default: when <= 1 GiB); "
                        "--no-ship-model: it must be at the same path on every node")
    g.add_argument("--part-rows", type=int, default=None, metavar="R", help="rows per part file (default 256)")


_RAY_ONLY = ("actors", "threads_per_actor", "batch_size", "gpus_per_actor", "ship_model", "part_rows")


def unread_without_ray(args: argparse.Namespace) -> str | None:
    """Why options of ``--ray`` runs were given to a single-process run (which would ignore them), or None."""
    given = ["--" + ("no-" if key == "ship_model" and getattr(args, key) is False else "") + key.replace("_", "-")
             for key in _RAY_ONLY if getattr(args, key, None) is not None]
    if given:
        return f"{' and '.join(given)} {'is' if len(given) == 1 else 'are'} for --ray runs (add --ray and --out)"
    return None


def wants_ray(args: argparse.Namespace) -> bool:
    return getattr(args, "ray", None) is not None or getattr(args, "out", None) is not None


def _options(args: argparse.Namespace) -> dict:
    if args.model in (None, "classical"):
        return classical_options(args)
    return {"providers": args.provider, "protocol": protocol(args), "selection": selection(args),
            "seed": args.seed, "lines": args.lines, "engine": getattr(args, "engine", "auto")}


def run(args: argparse.Namespace) -> int:
    if args.ray is None:
        return error_exit(PROG, "--out is for --ray runs; without --ray, results go to stdout")
    if not args.out:
        return error_exit(PROG, "--ray needs --out RESULTS.parquet (or .jsonl)")
    for name, label in _NOT_WITH_RAY.items():
        if getattr(args, name, None):
            return error_exit(PROG, f"{label} is not available with --ray")
    if args.every != 1:
        return error_exit(PROG, "--every is not available with --ray (videos are not expanded there)")
    # Ray records the process's command line (read from /proc, not sys.argv) as UTF-8: an argument that is
    # not made ray.init fail with a cause that named the cluster. Inside a folder such a name is an error row.
    odd = next((a for a in sys.argv if not is_utf8(a)), None)
    if odd is not None:
        return error_exit(PROG, f"the argument {printable(odd)} is not valid UTF-8, which Ray cannot record in its "
                                "job; rename the file, or pass the folder that holds it (it then gets an error row)")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"\n{PROG}: %(message)s"))
    logging.getLogger("sofi_edge.collection").addHandler(handler)     # worker failures and restarts
    try:
        from runtime.collection.ray_calibrate import calibrate_dataset, connect, require_ray
        from runtime.collection.results import output_format
        from runtime.pipeline.limits import check_max_pixels
        output_format(args.out)
        max_pixels = check_max_pixels(args.max_pixels)
        ray = require_ray()
        started = connect(args.ray)
    except SofiEdgeError as exc:
        return error_exit(PROG, exc)
    try:
        summary = calibrate_dataset(
            args.paths, None if args.model in (None, "classical") else args.model, out=args.out,
            actors=args.actors, batch_size=args.batch_size,
            options=_options(args), include_lines=args.include_lines,
            ship_model="auto" if args.ship_model is None else args.ship_model,
            **{key: getattr(args, key) for key in ("threads_per_actor", "gpus_per_actor", "part_rows")
               if getattr(args, key) is not None},             # left out: calibrate_dataset's defaults
            progress=args.progress is not False, max_pixels=max_pixels)
    except SofiEdgeError as exc:
        return error_exit(PROG, exc)
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted; the rows received so far are in {args.out}: rerun the same command to "
              "complete it", file=sys.stderr)
        return 130
    finally:
        if started:
            ray.shutdown()
    print(f"{PROG}: {summary.line()}", file=sys.stderr)
    if summary.pending:
        shown = ", ".join(printable(k) for k in summary.pending[:5]) + (" …" if len(summary.pending) > 5 else "")
        print(f"{PROG}: {len(summary.pending)} input(s) have no row because workers kept failing on them "
              f"({shown}); rerun the same command to retry them", file=sys.stderr)
    if summary.failed_total:
        print(f"{PROG}: {summary.failed_total} input(s) failed (rows with an error in {summary.out})", file=sys.stderr)
    return 1 if (summary.failed_total or summary.pending or not summary.complete) else 0
