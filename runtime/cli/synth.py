"""``sofi-edge synth``: a synthetic Manhattan-world street set with exact ground truth (GSV layout)."""
from __future__ import annotations

import argparse
import sys

from runtime.cli.common import Progress, StdoutError, add_progress_flag, error_exit, nonnegative_int, print_out
from runtime.errors import SofiEdgeError


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` → ``(W, H)``."""
    from runtime.evaluation.synth import MAX_SIDE, MIN_SIDE

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WxH (e.g. 640x640)") from None
    if w < MIN_SIDE or h < MIN_SIDE:
        raise argparse.ArgumentTypeError(f"size {text!r} is too small: both sides must be >= {MIN_SIDE} px")
    if w > MAX_SIDE or h > MAX_SIDE:
        raise argparse.ArgumentTypeError(f"size {text!r} is too large: both sides must be <= {MAX_SIDE} px")
    return w, h


def parse_range(text: str) -> tuple[float, float]:
    """``"A,B"`` (degrees, a uniform range) or ``"A"`` (that value for every image) → ``(A, B)``."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (1, 2):
        raise argparse.ArgumentTypeError(f"{text!r} is not A,B (a range in degrees) or A (a fixed value)")
    return values[0], values[-1]


def run(args: argparse.Namespace) -> int:
    from runtime.evaluation.synth import SynthRanges, write_dataset

    prog = "sofi-edge synth"
    if args.n < 1:
        return error_exit(prog, "--n must be >= 1")
    width, height = args.size
    try:
        # The camera's ranges, where given (the rest keep their defaults); checked before anything is written.
        given = {name: getattr(args, name) for name in ("pitch", "roll", "hfov") if getattr(args, name) is not None}
        ranges = SynthRanges(**given)
    except SofiEdgeError as exc:
        return error_exit(prog, str(exc).replace("SynthRanges.", "--"))
    show = args.progress if args.progress is not None else sys.stderr.isatty()
    progress = Progress(args.n, show)
    try:
        stats = write_dataset(args.out, args.n, args.seed, width, height, ranges=ranges, lines=args.lines,
                              progress=progress.step, scene=args.scene)
    except (SofiEdgeError, OSError) as exc:
        progress.clear()
        return error_exit(prog, exc)
    except MemoryError:
        progress.clear()
        return error_exit(prog, f"out of memory rendering {width}x{height} images (a render holds ~60 bytes a "
                                "pixel while drawn); use a smaller --size")
    except KeyboardInterrupt:
        progress.clear()
        print(f"{prog}: interrupted; {args.out} holds no ground truth (synthetic.csv) until a run completes",
              file=sys.stderr)
        return 130
    progress.clear()
    try:
        print_out(f"wrote {stats['n']} images ({width}x{height}) to {args.out} in {stats['seconds']:.1f} s "
                  f"({stats['images_per_s']:.2f} images/s, LSD included); ground truth in {stats['csv']}")
    except StdoutError as exc:                       # a full disk behind stdout: the set itself is written
        return error_exit(prog, f"the set is written, but {exc}")
    if stats["few_segments"]:
        print(f"{prog}: {stats['few_segments']} of them have fewer than 12 segments after 20 cameras (bare views "
              "at these ranges and size); synthetic.json lists each image's count", file=sys.stderr)
    return 0


def register(subparsers) -> None:
    from runtime.evaluation.synth import SCENES
    from runtime.pipeline.lines import BACKENDS

    p = subparsers.add_parser(
        "synth", help="render synthetic street or indoor scenes with exact camera ground truth",
        description="Render Manhattan-world street scenes (facades, windows, doors, road markings, sky, noise), "
                    "or rooms and corridors with --scene room, "
                    "under random pitch, roll, FoV, yaw and camera height, written in the Google Street View "
                    "layout: images/, lines/ (LSD segments), synthetic.csv (FoV, pitch, roll, focal, two "
                    "horizontal VPs) and synthetic.json. Evaluate with `sofi-edge eval --dataset synthetic`.")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output folder (created; an earlier run's synth_* files and ground truth there are replaced)")
    p.add_argument("--n", type=int, required=True, metavar="N", help="number of images")
    p.add_argument("--seed", type=nonnegative_int, default=0, metavar="S",
                   help="random seed (image i depends on S and i only)")
    p.add_argument("--size", type=parse_size, default=(640, 640), metavar="WxH", help="image size (default 640x640)")
    p.add_argument("--scene", choices=SCENES, default="street",
                   help="street (facades, road; the default) or room (rooms and corridors seen from inside: "
                        "floor tiles or planks, ceiling panels or lights, doors, windows, frames)")
    for name, what, default, example in (
            ("pitch", "camera pitch", "-25,25", ""), ("roll", "camera roll", "-15,15", ""),
            ("hfov", "horizontal field of view", "45,100", "; e.g. --hfov 50.7 --pitch -10,10 --roll -5,5 --size "
                                                          "640x480 for a York-Urban-like camera")):
        p.add_argument(f"--{name}", type=parse_range, default=None, metavar="A,B",
                       help=f"{what} in degrees, drawn uniformly from A to B, or A for every image (default "
                            f"{default}){example}")
    p.add_argument("--lines", choices=("auto",) + BACKENDS, default="auto", help="LSD backend for the line files")
    add_progress_flag(p)
    p.set_defaults(func=run)
