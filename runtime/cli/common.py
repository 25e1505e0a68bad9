"""What the ``sofi-edge`` commands share: the pipeline flags, the error exit, the progress bar.

Every package's commands use these (``export`` and ``benchmarks`` too), so a flag
means the same everywhere and every command fails the same way: one line
``PROG: error: MESSAGE`` on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import math
import re
import sys

EXIT_UNUSABLE = 2            # nothing could run (bad arguments, unusable model or data)


def error_exit(prog: str, message: object) -> int:
    """Print ``PROG: error: MESSAGE`` on stderr; returns the exit status for "nothing could run"."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_UNUSABLE


def add_session_flags(p: argparse.ArgumentParser) -> None:
    """``--threads``, ``--provider`` and ``--engine``: how the model's session runs."""
    from runtime.pipeline.session import PROVIDER_CHOICES

    p.add_argument("--threads", type=int, metavar="N",
                   help="intra-op threads, 1 to 4 per CPU (OpenVINO: INFERENCE_NUM_THREADS; default: the engine's choice)")
    p.add_argument("--provider", choices=PROVIDER_CHOICES, default="auto",
                   help="auto: CUDA when onnxruntime-gpu sees a GPU, else CPU")
    add_engine_flag(p)


def add_engine_flag(p: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--engine``: which inference engine runs the model (calibrate, eval, bench)."""
    from runtime.pipeline.engines import ENGINE_CHOICES

    p.add_argument("--engine", choices=ENGINE_CHOICES, default="auto",
                   help=help or "inference engine: auto (OpenVINO when installed and able to read the model, "
                                "but onnxruntime for SOFI's custom-op export off Intel CPUs, where it measured "
                                "faster; see docs/engines.md), onnxruntime, or openvino (the openvino extra)")


def seed_type(text: str) -> int:
    """``--seed``: an integer numpy's generators take, refused at the command line (exit 2) rather than by
    numpy on each input. The top is the network's (RandomState's) less what the classical ensemble adds."""
    from runtime.classical.calibrator import MAX_ENSEMBLE
    from runtime.pipeline.queries import MAX_SEED

    top = MAX_SEED - (MAX_ENSEMBLE - 1)
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= seed <= top:
        raise argparse.ArgumentTypeError(f"must be 0 to {top} (2^32 - 1 less the {MAX_ENSEMBLE - 1} seeds the "
                                         f"ensemble adds), got {seed}")
    return seed


def nonnegative_int(text: str) -> int:
    """A seed that only ``default_rng`` takes (any integer >= 0)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def add_lines_flags(p: argparse.ArgumentParser) -> None:
    """``--lines``, ``--selection``, ``--seed`` and ``--ensemble``: which segments the network gets, and the
    classical calibrator's seeds."""
    from runtime.pipeline.lines import BACKENDS
    from runtime.pipeline.queries import SELECTIONS

    p.add_argument("--lines", choices=("auto",) + BACKENDS, default="auto", help="line-detector (LSD) backend")
    p.add_argument("--selection", choices=SELECTIONS, default=None,
                   help="network models only: longest: the 512 longest segments (default, deterministic); "
                        "official: 512 drawn by length from --seed")
    p.add_argument("--seed", type=seed_type, default=0,
                   help="seed of --selection official; with the classical calibrator, of its RANSAC (0 to 2^32 - 32)")
    p.add_argument("--ensemble", type=int, default=1, metavar="N",
                   help="classical calibrator only: fit the vanishing points with N seeds (--seed, --seed+1, ...) "
                        "and report the fit with the median horizon; steadier on real photos, N times the time "
                        "(default 1)")


def _pixel_pair(text: str) -> tuple[float, float]:
    """``"CX,CY"`` → two finite floats (argparse type of ``--principal-point``)."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        cx, cy = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected CX,CY in pixels (e.g. 320.5,240), got {text!r}") from None
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise argparse.ArgumentTypeError(f"expected two finite numbers, got {text!r}")
    return cx, cy


PAIR_FLAGS = ("--principal-point", "--pitch", "--roll", "--hfov")   # values "X,Y" that may start with a minus
_PAIR = re.compile(r"^-(?:[0-9.]|inf|nan)", re.IGNORECASE)          # "-inf,0" too: the range check names it


def attach_pair_values(argv: list[str]) -> list[str]:
    """``--principal-point -5,10`` → ``--principal-point=-5,10``: argparse takes a value that starts with
    "-" for an option unless it is a plain negative number, so such a point would fail with "expected one
    argument" instead of the calibrator's own message (a point outside the image is that image's error)."""
    out: list[str] = []
    for token in argv:
        if out and out[-1] in PAIR_FLAGS and _PAIR.match(token):
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def add_camera_flags(p: argparse.ArgumentParser) -> None:
    """``--focal-px``, ``--focal-sigma``, ``--no-exif`` and ``--principal-point``: a known camera, for the classical
    calibrator."""
    p.add_argument("--focal-px", type=float, default=None, metavar="F",
                   help="classical calibrator only: the camera's known focal length in pixels (the FoV is then "
                        "this one, and the horizon follows from the zenith)")
    p.add_argument("--focal-sigma", type=float, default=None, metavar="S",
                   help="classical calibrator only, with a given focal: its relative 1-sigma (0.1: known to about "
                        "10 %%, e.g. from EXIF); the focal is then a prior, combined with the vanishing points', "
                        "instead of held")
    p.add_argument("--no-exif", dest="exif", action="store_false",
                   help="classical calibrator only: do not take a photo's EXIF focal (35 mm equivalent, or focal "
                        "and sensor density) as a prior of 10 %% (it is read by default)")
    p.add_argument("--principal-point", type=_pixel_pair, default=None, metavar="CX,CY",
                   help="classical calibrator only: the camera's known principal point in pixels (default: the "
                        "image centre); K, the horizon and the vanishing points then refer to it")


def classical_options(args: argparse.Namespace) -> dict:
    """``ClassicalCalibrator`` keywords of the lines flags (``--lines``, ``--seed``, ``--ensemble``) and the
    camera flags; the defaults are left out, so that a collection run's recorded options stay those of
    earlier versions."""
    from runtime.classical.vanishing import VPParams

    opts: dict = {"lines": args.lines}
    if args.seed != 0:
        opts["params"] = VPParams(seed=args.seed)
    if args.ensemble != 1:
        opts["ensemble"] = args.ensemble
    if getattr(args, "focal_px", None) is not None:
        opts["focal_px"] = args.focal_px
    if getattr(args, "principal_point", None) is not None:
        opts["principal_point"] = args.principal_point
    if getattr(args, "focal_sigma", None) is not None:
        opts["focal_sigma"] = args.focal_sigma
    if getattr(args, "exif", True) is False:
        opts["exif"] = False
    return opts


class StdoutError(Exception):
    """stdout cannot take the results (a full disk, an I/O error): the command stops (exit 2)."""


def print_out(text: str) -> None:
    """``text`` on stdout, flushed; a write that fails is a ``StdoutError`` (BrokenPipeError is left to
    ``main``, which ends quietly when the reader has left, ``| head``)."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        raise
    except OSError as exc:
        raise StdoutError(f"cannot write the results to stdout ({exc.strerror or exc})") from None


def check_engine(args: argparse.Namespace) -> str | None:
    """Why ``--engine`` / ``--provider`` cannot run as given (asked of the classical calibrator), or None."""
    given = [f"--{key} {getattr(args, key)}" for key in ("engine", "provider")
             if getattr(args, key, "auto") != "auto"]
    if given and args.model in (None, "classical"):
        return (f"{' and '.join(given)} choose how a network model runs (--model MODEL.onnx); the classical "
                "calibrator runs no inference engine")
    return None


# Left out on the command line: Calibrator's own defaults, spelled out for the collection run's record
# (eval's --protocol follows each dataset's official one, evaluation.evaluate.DEFAULT_PROTOCOL).


def selection(args: argparse.Namespace) -> str:
    """The network's segment selection: ``--selection``, else the deterministic default."""
    from runtime.pipeline.queries import DEFAULT_SELECTION

    return args.selection or DEFAULT_SELECTION


def protocol(args: argparse.Namespace) -> str:
    """calibrate's network input protocol: ``--protocol``, else centre crop."""
    from runtime.pipeline.image import DEFAULT_IMAGE_PROTOCOL

    return args.protocol or DEFAULT_IMAGE_PROTOCOL


def check_unread(args: argparse.Namespace) -> str | None:
    """Why a flag was given that this run would not read, or None: a flag quietly ignored would let a user
    believe it took effect (``--selection official`` with the classical calibrator, ``--seed`` with the
    deterministic selection)."""
    if args.model in (None, "classical"):
        given = [f"--{key}" for key in ("protocol", "selection", "threads") if getattr(args, key, None) is not None]
        if given:
            return (f"{' and '.join(given)} {'is' if len(given) == 1 else 'are'} for a network model "
                    "(--model MODEL.onnx): the classical calibrator takes the whole image, all of its segments "
                    "and one thread")
        return None
    seeded = "--seeds" if getattr(args, "seeds", None) is not None else "--seed" if args.seed != 0 else None
    if seeded and selection(args) != "official":
        return (f"{seeded} draws the segments of --selection official; with --selection "
                f"{selection(args)} a network model draws nothing (add --selection official)")
    return None


def check_camera(args: argparse.Namespace) -> str | None:
    """Why ``--focal-px`` / ``--focal-sigma`` / ``--principal-point`` / ``--no-exif`` cannot run as given, or None."""
    from runtime.classical.calibrator import FOCAL_SIGMA_RANGE

    given = [flag for flag, key in (("--focal-px", "focal_px"), ("--focal-sigma", "focal_sigma"),
                                    ("--principal-point", "principal_point"))
             if getattr(args, key, None) is not None] + (["--no-exif"] if getattr(args, "exif", True) is False else [])
    if given and args.model not in (None, "classical"):
        return (f"{' and '.join(given)} are for the classical calibrator (no --model): the networks were trained "
                "with the principal point at the image centre and estimate the focal themselves")
    focal = getattr(args, "focal_px", None)
    if focal is not None and not (math.isfinite(focal) and focal > 0):
        return f"--focal-px must be a finite number of pixels > 0, got {focal:g}"
    sigma = getattr(args, "focal_sigma", None)
    if sigma is not None:
        lo, hi = FOCAL_SIGMA_RANGE
        if not (math.isfinite(sigma) and lo <= sigma <= hi):
            return f"--focal-sigma must be a number from {lo:g} to {hi:g} (0.1: known to about 10 %), got {sigma:g}"
        if focal is None and getattr(args, "camera", None) is None:
            return "--focal-sigma is the given focal's uncertainty: give --focal-px too (or eval's --camera dataset)"
    return None


def check_ensemble(args: argparse.Namespace) -> str | None:
    """Why ``--ensemble`` cannot run as given (out of range, or with a network model), or None."""
    from runtime.classical.calibrator import MAX_ENSEMBLE

    if not 1 <= args.ensemble <= MAX_ENSEMBLE:
        return f"--ensemble must be from 1 to {MAX_ENSEMBLE}, got {args.ensemble}"
    if args.ensemble != 1 and args.model not in (None, "classical"):
        return "--ensemble is for the classical calibrator (no --model); a network model has no RANSAC to reseed"
    return None


def add_progress_flag(p: argparse.ArgumentParser, default: str = "when stderr is a terminal") -> None:
    """``--progress/--no-progress``: a progress bar on stderr (``default`` says when it is on by default)."""
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help=f"progress bar on stderr (default: {default})")


class Progress:
    """A one-line progress bar on stderr, cleared before anything else is printed."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.done, self.enabled, self.label = total, 0, enabled and total > 0, ""

    def clear(self) -> None:
        if self.enabled:
            sys.stderr.write("\r\033[K")

    def draw(self) -> None:
        if self.enabled:
            width = 30
            filled = int(width * self.done / self.total)
            sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} {self.label[-40:]}")
            sys.stderr.flush()

    def step(self, label: str) -> None:
        self.done, self.label = min(self.done + 1, self.total), label
        self.draw()
