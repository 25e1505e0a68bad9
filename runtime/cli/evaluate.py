"""``sofi-edge eval``: official errors and horizon AUC of a model on GSV, HLW, Holicity, ECD, YUD or a synthetic set."""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from runtime.cli.common import (Progress, add_camera_flags, add_lines_flags, add_progress_flag, add_session_flags,
                                check_camera, check_engine, check_ensemble, check_unread, classical_options, error_exit,
                                seed_type, selection)
from runtime.errors import SofiEdgeError


def _print_summary(summary: dict, paths: dict) -> None:
    print(f"{summary['dataset']}: {summary['images'] + summary['failed']} images ({summary['failed']} failed), "
          f"model {summary['model']}, layer {summary['layer']}, protocol {summary['protocol']}, "
          f"lines {summary['lines']}")
    print(f"{'':10} {'mean':>9} {'median':>9} {'max':>9}")
    for col, s in summary["errors"].items():
        print(f"{col:10} {s['mean']:9.4f} {s['median']:9.4f} {s['max']:9.4f}")
    print(f"horizon AUC ({summary['auc_rule']}) " + "  ".join(f"@{t}: {v:.2f}" for t, v in summary["auc"].items()))
    if summary["failed"]:
        print(f"  failed images count as misses; over the {summary['images']} that ran: "
              + "  ".join(f"@{t}: {v:.2f}" for t, v in summary["auc_ran"].items()))
    for name, sub in summary.get("subsets", {}).items():
        print(f"  subset {name}: {sub['images']} images, AUC@0.25 {sub['auc@0.25']:.2f}")
    conf = summary.get("confidence")
    if conf:
        print(f"  most confident {100 * conf['fraction']:.0f} %: AUC@0.25 {conf['auc@0.25_confident']:.2f} "
              f"(all {conf['auc@0.25_all']:.2f}); errors > 0.1: {conf['large_errors']}, "
              f"{conf['large_errors_in_least_confident']} of them in the least confident "
              f"{100 - 100 * conf['fraction']:.0f} %; {conf['unreliable']} flagged unreliable")
    if summary["images_per_s"]:
        print(f"{summary['images_per_s']:.2f} images/s (median calibrate {summary['calibrate_ms_median']:.1f} ms)")
    print(f"wrote {paths['csv']}, {paths['summary']}, {paths['plot']}")


PROG = "sofi-edge eval"
MAX_SEEDS = 100                    # --seeds runs the whole evaluation once per seed


def parse_seeds(spec: str) -> list[int]:
    """``--seeds``: ``A-B`` (inclusive) or ``A,B,C`` → distinct non-negative seeds, in order."""
    try:
        if "-" in spec:
            lo, hi = (int(v) for v in spec.split("-"))
            seeds = list(range(lo, hi + 1))
            if hi < lo:
                raise ValueError
        else:
            seeds = [int(v) for v in spec.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A-B (A ≤ B) or A,B,C with integers, got {spec!r}") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds) or len(seeds) > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"expected 1 to {MAX_SEEDS} distinct seeds ≥ 0, got {spec!r}")
    seed_type(str(max(seeds)))                    # within what numpy's generators take (>= 0 is checked above)
    return seeds


def _seed_spread(per_seed: dict[int, dict]) -> dict:
    """Mean, standard deviation (n − 1), min and max of each AUC over the seeds' summaries."""
    first = next(iter(per_seed.values()))
    values = {f"auc@{t}": [s["auc"][t] for s in per_seed.values()] for t in first["auc"]}
    for name in first.get("subsets", {}):
        values[f"subset {name} auc@0.25"] = [s["subsets"][name]["auc@0.25"] for s in per_seed.values()]
    return {k: {"mean": statistics.fmean(v), "std": statistics.stdev(v) if len(v) > 1 else 0.0,
                "min": min(v), "max": max(v)} for k, v in values.items()}


def run(args: argparse.Namespace) -> int:
    if (why := check_unread(args)) is not None:
        return error_exit(PROG, why)
    if args.seeds is None:
        return _run_one(args, Path(args.out or f"eval-{args.dataset}"))
    # Each seed is a whole evaluation in OUT/seed-S; then the spread of the AUCs (docs/evaluation.md).
    import json

    from runtime.pipeline.files import replace_file

    if args.seed != 0:
        return error_exit(PROG, "give --seed S or --seeds A-B, not both")
    out = Path(args.out or f"eval-{args.dataset}")
    codes, per_seed = [], {}
    for seed in args.seeds:
        summary: dict = {}
        codes.append(_run_one(argparse.Namespace(**{**vars(args), "seed": seed}), out / f"seed-{seed}", summary,
                              warn=not per_seed))        # the split's warnings once, not once per seed
        if not summary:                               # nothing could run (the data, the model): no other seed can
            return codes[-1]
        per_seed[seed] = summary
    spread = _seed_spread(per_seed)
    report = {"seeds": list(per_seed), "auc_rule": next(iter(per_seed.values()))["auc_rule"],
              "ensemble": args.ensemble, "focal_px": args.focal_px, "focal_sigma": args.focal_sigma, "principal_point": args.principal_point, "camera": args.camera,
              "exif": args.exif if args.model == "classical" else None, "spread": spread,
              "per_seed": {str(s): {"auc": v["auc"], "subsets": v.get("subsets", {})} for s, v in per_seed.items()}}
    try:
        out.mkdir(parents=True, exist_ok=True)
        replace_file(out / "seeds.json", json.dumps(report, indent=2).encode())
    except OSError as exc:
        return error_exit(PROG, exc)
    for k, v in spread.items():
        print(f"{k} over {len(per_seed)} seeds: {v['mean']:.2f} ± {v['std']:.2f} ({v['min']:.2f}–{v['max']:.2f})")
    print(f"wrote {out / 'seeds.json'}")
    return max(codes)


def _check_dataset_camera(args: argparse.Namespace) -> str | None:
    """Why ``--camera dataset`` cannot run as given, or None."""
    if args.camera is None:
        return None
    if args.model != "classical":
        return "--camera dataset is for the classical calibrator (--model classical); a network estimates its camera"
    if args.focal_px is not None or args.principal_point is not None:
        return "--camera dataset gives each image its own camera; leave out --focal-px and --principal-point"
    if args.dataset in ("ecd", "hlw"):
        return f"--camera dataset needs a dataset that annotates the camera; {args.dataset} gives only the horizon"
    return None


def _warn_repeated(items: list, split: Path) -> None:
    """Say so on stderr when the split lists an image more than once: each listing is scored (as the official
    scripts, which walk the rows, score it), so such an image weighs more in every AUC."""
    from collections import Counter

    from runtime.pipeline.sources import printable

    repeated = {name: n for name, n in Counter(item.name for item in items).items() if n > 1}
    if repeated:
        name, n = next(iter(repeated.items()))
        print(f"{PROG}: {len(repeated)} image(s) are listed more than once in {printable(str(split))} "
              f"({printable(name)} {n} times{', …' if len(repeated) > 1 else ''}); each listing is scored",
              file=sys.stderr)


def _run_one(args: argparse.Namespace, out: Path, summary_out: dict | None = None, warn: bool = True) -> int:
    """One evaluation with ``args`` (``args.seed``) into ``out``; its summary also into ``summary_out``;
    ``warn``: say what is odd about the split (the first of several seeds' runs)."""
    from runtime.evaluation.datasets import read_dataset
    from runtime.pipeline.files import unwritable_folder
    from runtime.evaluation.evaluate import (DEFAULT_AUC, DEFAULT_PROTOCOL, evaluate, load_predictor, summarize,
                                             write_outputs)

    if (why := check_ensemble(args) or check_camera(args) or check_engine(args)
            or _check_dataset_camera(args)) is not None:
        return error_exit(PROG, why)
    if args.limit is not None and args.limit < 1:
        return error_exit(PROG, f"--limit must be at least 1 (got {args.limit}); leave it out for every image")
    protocol = args.protocol or DEFAULT_PROTOCOL[args.dataset]
    try:
        items, split = read_dataset(args.dataset, args.root, args.split)
        if args.official_lines and any(item.lines is None for item in items):
            return error_exit(PROG, f"--official-lines: the {args.dataset} layout ships no line files; leave it out "
                                    "(LSD detects the segments)")
        if args.limit is not None:
            items = items[:args.limit]
        if warn:
            _warn_repeated(items, split)
        extra = {k: v for k, v in classical_options(args).items() if k != "lines"} if args.model == "classical" else {
            "providers": args.provider, "threads": args.threads, "protocol": protocol,
            "selection": selection(args), "seed": args.seed, "engine": args.engine}
        predictor = load_predictor(args.model, args.layer, lines=args.lines, **extra)
        engine = getattr(getattr(predictor, "calibrator", predictor), "engine", None)
        if engine:
            reason = getattr(predictor, "calibrator", predictor).engine_reason
            print(f"{PROG}: engine {engine} ({reason})", file=sys.stderr)
    except SofiEdgeError as exc:
        return error_exit(PROG, exc)
    if (why := unwritable_folder(out)) is not None:          # found now, not after hours of calibration
        return error_exit(PROG, why)
    show = args.progress if args.progress is not None else sys.stderr.isatty()
    progress = Progress(len(items), show)
    run_ = evaluate(items, predictor, official_lines=args.official_lines, progress=progress.step, camera=args.camera)
    progress.clear()
    lines = "official line files" if args.official_lines else f"LSD ({predictor.lines_backend})"
    meta = {"dataset": args.dataset, "root": str(args.root), "split": str(split), "model": args.model,
            "layer": args.layer, "protocol": protocol if args.model != "classical" else "none",
            "lines": lines, "selection": selection(args) if args.model != "classical" else "none",
            "seed": args.seed, "ensemble": args.ensemble,
            "focal_px": args.focal_px, "focal_sigma": args.focal_sigma, "principal_point": args.principal_point,
            "camera": args.camera, "exif": args.exif if args.model == "classical" else None}
    summary = summarize(run_, auc_rule=args.auc or DEFAULT_AUC[args.dataset], **meta)
    try:
        paths = write_outputs(run_, summary, out)
    except (SofiEdgeError, OSError) as exc:
        return error_exit(PROG, exc)
    if summary_out is not None:
        summary_out.update(summary)
    from runtime.pipeline.sources import printable
    for name, msg in run_.failures:
        print(f"{PROG}: {printable(name)}: {printable(str(msg))}; skipped", file=sys.stderr)
    _print_summary(summary, paths)
    return 2 if not run_.rows else 1 if run_.failures else 0


def register(subparsers) -> None:
    from runtime.evaluation.datasets import DATASETS
    from runtime.evaluation.evaluate import LAYERS
    from runtime.evaluation.metrics import AUC_RULES
    from runtime.pipeline.image import PROTOCOLS

    p = subparsers.add_parser(
        "eval", help="evaluate a model on GSV, HLW, Holicity, ECD, YUD or a synthetic set (official metrics)",
        description="Per-image up-direction, pitch, roll and FoV errors (degrees) and horizon error (fraction "
                    "of the image height) by the official formulas; mean/median/max and the horizon AUC at "
                    "0.10/0.15/0.25 (an image that fails counts as a miss); writes per_image.csv, summary.json "
                    "and cumulative_errors.png. "
                    "Exit status 1 if some images failed (listed in the summary), 2 if nothing could run (every "
                    "image failed, or the data, model or --out folder cannot be used).")
    p.add_argument("--dataset", required=True, choices=DATASETS)
    p.add_argument("--root", required=True, metavar="DIR", help="dataset folder (see docs/evaluation.md for each layout)")
    p.add_argument("--model", required=True, metavar="MODEL.onnx",
                   help="model written by `sofi-edge export`, or 'classical' (weight-free vanishing points)")
    p.add_argument("--layer", choices=tuple(LAYERS), default="final",
                   help="decoder layer to evaluate: final, or aux4 (decoder layer 4, what the official GSV/"
                        "Holicity numbers report; needs a model exported with --aux)")
    p.add_argument("--official-lines", action="store_true",
                   help="use the line files shipped with the dataset instead of running LSD")
    p.add_argument("--split", metavar="CSV", help="split/annotation file (default: looked up under --root)")
    p.add_argument("--out", metavar="DIR", help="output folder (default eval-DATASET)")
    p.add_argument("--limit", type=int, metavar="N", help="only the first N images")
    p.add_argument("--auc", choices=tuple(AUC_RULES), default=None,
                   help="how the horizon AUC integrates the cumulative error curve: trapezoid (Lezama's "
                        "calc_auc.m, the ECD/YUD tables; default for ecd and yud) or step (SOFI's results.py "
                        "AA(); default for gsv, hlw, holicity and synthetic)")
    p.add_argument("--protocol", choices=PROTOCOLS, default=None,
                   help="network input: default resize for gsv/holicity (official), crop for hlw (official), "
                        "ecd, yud and synthetic (non-square photos)")
    add_lines_flags(p)
    add_camera_flags(p)
    p.add_argument("--camera", choices=("dataset",), default=None,
                   help="classical calibrator only: give each image the camera its annotation holds (focal; "
                        "principal point for YUD) — the calibrated-camera protocol, beside the blind one")
    p.add_argument("--seeds", type=parse_seeds, metavar="A-B|A,B,C",
                   help="evaluate once per seed (instead of --seed), each into OUT/seed-S, and report the mean ± sd "
                        "of the AUCs over them in OUT/seeds.json: the classical calibrator's RANSAC and the "
                        "networks' --selection official move with the seed")
    add_session_flags(p)
    add_progress_flag(p)
    p.set_defaults(func=run)
