"""``sofi-edge calibrate``: calibrate image files, folders and videos with an exported model."""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import cv2

from runtime.cli.common import (Progress, add_camera_flags, add_lines_flags, add_progress_flag, add_session_flags,
                                StdoutError, check_camera, check_engine, check_ensemble, check_unread,
                                classical_options, error_exit, print_out, protocol, selection)
from runtime.errors import ImageReadError, InputTooLargeError, InvalidOptionError, ModelRunError, SofiEdgeError
from runtime.collection.inputs import input_key
from runtime.pipeline.image import load_bgr, save_image
from runtime.pipeline.sources import (IMAGE_EXTS, VIDEO_EXTS, Source, expand_inputs, frames,  # noqa: F401 - also read
                                      is_utf8, printable)                                       # from here

PROGRESS_MIN_ITEMS = 10      # below this, a progress bar is noise


def _row(name: str, d: dict) -> str:
    lines = d["lines"]
    return (f"{d['pitch']:+8.2f} {d['roll']:+8.2f} {d['vfov']:7.2f} {d['hfov']:7.2f} {d['focal_px']:9.1f} "
            f"{lines['count']:5d} {lines['vertical']:4d} {lines['horizontal']:4d}  {printable(name)}")


TABLE_HEADER = f"{'pitch':>8} {'roll':>8} {'vfov':>7} {'hfov':>7} {'focal_px':>9} {'lines':>5} {'vert':>4} {'hor':>4}  input"


NAME_BYTES = 200             # a drawing's stem, in bytes: room for "_f000000_NNN.jpg" within NAME_MAX (255)


def _short_stem(stem: str) -> str:
    """``stem`` cut to ``NAME_BYTES`` bytes: at a character boundary when it is UTF-8, else byte for byte
    (a name that is not UTF-8 keeps its bytes)."""
    raw = os.fsencode(stem)
    if len(raw) <= NAME_BYTES:
        return stem
    if is_utf8(stem):
        return raw[:NAME_BYTES].decode("utf-8", "ignore")
    return os.fsdecode(raw[:NAME_BYTES])


class DrawWriter:
    """Writes annotated images to a folder under unique names, never over a file already there."""

    def __init__(self, folder: str | None) -> None:
        self.folder = Path(folder) if folder else None
        self.used: set[str] = set()
        if folder is not None and not folder:
            raise InvalidOptionError("--draw needs a folder name (it was empty)")
        if self.folder:
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise InvalidOptionError(f"--draw {printable(folder)}: cannot make that folder "
                                         f"({exc.strerror or exc}); name a new or existing folder.") from None

    def write(self, source: Source, frame: int | None, image, cal) -> None:
        if not self.folder:
            return
        stem = _short_stem(source.path.stem)
        stem = stem if frame is None else f"{stem}_f{frame:06d}"
        name, n = f"{stem}.jpg", 1
        # A file already there is never replaced: "a.jpg" drawn into the folder that holds it (or holds
        # another a.jpg) becomes "a_2.jpg"; a rerun into the same folder adds "_2", "_3", ...
        while name in self.used or os.path.lexists(self.folder / name):
            n += 1
            name = f"{stem}_{n}.jpg"
        self.used.add(name)
        target = self.folder / name
        try:
            if not save_image(target, cal.draw(image), exclusive=True):
                raise OSError("OpenCV cannot encode the drawing")
        except OSError as exc:
            raise ImageReadError(f"cannot write {printable(str(target))} ({exc.strerror or exc}); check the "
                                 "--draw folder.") from None


def run(args: argparse.Namespace) -> int:
    from runtime.pipeline.calibrator import Calibrator
    from runtime.pipeline.limits import check_max_pixels, check_threads

    prog = "sofi-edge calibrate"
    from runtime.cli import calibrate_ray
    if (why := check_ensemble(args) or check_camera(args) or check_engine(args) or check_unread(args)) is not None:
        return error_exit(prog, why)
    if calibrate_ray.wants_ray(args):
        return calibrate_ray.run(args)
    if (why := calibrate_ray.unread_without_ray(args)) is not None:
        return error_exit(prog, why)
    if args.include_lines and not args.json:
        return error_exit(prog, "--include-lines adds the segments to --json's objects; the table has no room "
                                "for them (add --json)")
    if args.every < 1:
        return error_exit(prog, "--every must be >= 1")
    try:
        threads = check_threads(args.threads)
        max_pixels = check_max_pixels(args.max_pixels)
        if args.model in (None, "classical"):
            from runtime.classical.calibrator import ClassicalCalibrator
            # Per image, "no reliable vanishing points" is then reported and skipped like any failure.
            calibrator = ClassicalCalibrator(**classical_options(args), on_unreliable="raise")
        else:
            calibrator = Calibrator(args.model, args.provider, threads, protocol=protocol(args),
                                    selection=selection(args), seed=args.seed, lines=args.lines,
                                    engine=args.engine, max_pixels=max_pixels)
            print(f"{prog}: engine {calibrator.engine} ({calibrator.engine_reason})", file=sys.stderr)
    except SofiEdgeError as exc:
        return error_exit(prog, exc)
    sources, bad = expand_inputs(args.paths)
    try:
        drawer = DrawWriter(args.draw)
    except SofiEdgeError as exc:
        return error_exit(prog, exc)
    for path, why in bad:
        print(f"{prog}: {printable(path)}: {why}; skipped", file=sys.stderr)
    total = sum(s.count(args.every) for s in sources)
    show = args.progress if args.progress is not None else (sys.stderr.isatty() and total >= PROGRESS_MIN_ITEMS)
    batch = _Batch(prog, args, calibrator, max_pixels, drawer, Progress(total, show), failed=len(bad))
    try:
        if not args.json:
            batch.out(TABLE_HEADER)
        for source in sources:
            batch.calibrate_source(source)
    except StdoutError as exc:
        batch.progress.clear()
        return error_exit(prog, exc)
    except ModelRunError as exc:               # the model, not an input, is broken: every input would fail alike
        batch.progress.clear()
        return error_exit(prog, exc)
    except KeyboardInterrupt:
        batch.progress.clear()
        print(f"{prog}: interrupted: {batch.done} calibrated, {batch.failed} failed before it", file=sys.stderr)
        return 130
    batch.progress.clear()
    if batch.failed or batch.undrawn:
        drawings = f", {batch.undrawn} drawing(s) not written" if batch.undrawn else ""
        print(f"{prog}: {batch.failed} input(s) failed, {batch.done} calibrated{drawings}", file=sys.stderr)
    return 1 if batch.failed or batch.undrawn else 0


class _Batch:
    """One calibrate run's inputs, in order: each one's row on stdout or its failure on stderr, and the counts."""

    def __init__(self, prog: str, args: argparse.Namespace, calibrator, max_pixels: int | None,
                 drawer: DrawWriter, progress: Progress, failed: int) -> None:
        self.prog, self.args, self.calibrator, self.max_pixels = prog, args, calibrator, max_pixels
        self.drawer, self.progress = drawer, progress
        self.failed, self.done, self.undrawn = failed, 0, 0
        self.exif_reading = None                  # the classical calibrator takes a photo's EXIF focal
        if getattr(calibrator, "reads_exif", False):
            from runtime.pipeline.exif import exif_reading
            self.exif_reading = exif_reading

    def out(self, text: str) -> None:
        print_out(text)

    def emit(self, text: str) -> None:
        self.progress.clear()
        self.out(text)
        self.progress.draw()

    def report(self, name: str, exc: Exception, outcome: str = "skipped") -> None:
        self.progress.clear()
        text = str(exc) if str(exc).startswith((name, printable(name))) else f"{name}: {exc}"
        print(f"{self.prog}: {printable(text).rstrip('.')}; {outcome}", file=sys.stderr, flush=True)
        self.progress.draw()

    def calibrate_source(self, source: Source) -> None:
        try:
            for frame, image in frames(source, self.args.every, self.max_pixels):
                self.calibrate_one(source, frame, image)
        except ModelRunError:                     # the model's failure stops the run (run() says so)
            raise
        except SofiEdgeError as exc:              # the video itself (it cannot be opened, its frames too large)
            self.failed += 1
            self.report(str(source.path), exc)

    def calibrate_one(self, source: Source, frame: int | None, image) -> None:
        name = str(source.path) if frame is None else f"{source.path}#{frame}"
        try:
            bgr = load_bgr(image, self.max_pixels)
            # The classical calibrator takes a photo file's EXIF focal as a prior (not a video's frames).
            if self.exif_reading is not None and frame is None:
                cal = self.calibrator.calibrate(bgr, exif=self.exif_reading(image))
            else:
                cal = self.calibrator.calibrate(bgr)
        except ModelRunError:
            raise
        except MemoryError:
            self.failed += 1
            self.report(name, InputTooLargeError("out of memory while calibrating this input; downscale it or "
                                                 "lower --max-pixels"))
        except (SofiEdgeError, cv2.error, OSError, ValueError) as exc:
            self.failed += 1
            self.report(name, exc)
        else:
            self.done += 1
            d = cal.to_dict(include_lines=self.args.include_lines)
            if self.args.json:
                head = {"input": input_key(str(source.path))} | ({} if frame is None else {"frame": frame})
                self.emit(json.dumps(head | d))
            else:
                self.emit(_row(name, d))
            try:                                   # the row is out: a drawing that fails is reported on its own
                self.drawer.write(source, frame, bgr, cal)
            except MemoryError:
                self.undrawn += 1
                self.report(name, InputTooLargeError("out of memory while drawing it"), "not drawn")
            except (SofiEdgeError, cv2.error, OSError, ValueError) as exc:
                self.undrawn += 1
                self.report(name, exc, "not drawn")
        self.progress.step(printable(name))


def register(subparsers) -> None:
    from runtime import constants as C
    from runtime.pipeline.image import PROTOCOLS

    p = subparsers.add_parser(
        "calibrate", help="estimate pitch, roll, FoV and horizon of images and videos",
        description="Calibrate images, folders of images (recursively) and videos (every K-th frame) with an "
                    "ONNX model written by `sofi-edge export`, or without weights from vanishing points (the "
                    "default). Angles in degrees; see docs/conventions.md for the sign conventions. Unreadable inputs are reported and skipped; the exit status is 1 if any failed.")
    p.add_argument("paths", nargs="+", metavar="PATH", help="image files, folders or video files")
    p.add_argument("--model", default=None, metavar="MODEL.onnx",
                   help="exported model, or 'classical' (the default: weight-free vanishing points)")
    p.add_argument("--json", action="store_true", help="one JSON object per image on stdout (else a table)")
    p.add_argument("--include-lines", action="store_true", help="with --json: every segment with class and score")
    p.add_argument("--draw", metavar="OUT_DIR", help="write images annotated with horizon, zenith and lines into this folder "
                                                    "(a file already there is never replaced: a.jpg becomes a_2.jpg)")
    add_session_flags(p)
    p.add_argument("--max-pixels", type=float, default=C.MAX_IMAGE_PIXELS, metavar="N",
                   help=f"refuse images and video frames of more pixels, before decoding them "
                        f"(default {C.MAX_IMAGE_PIXELS:.0e} = {C.MAX_IMAGE_PIXELS // 10**6} MP; 0: no limit)")
    p.add_argument("--every", type=int, default=1, metavar="K", help="videos: use every K-th frame (default 1)")
    p.add_argument("--protocol", choices=PROTOCOLS, default=None,
                   help="network models only: crop: centre square for the network (official HLW protocol, "
                        "default); resize: stretch")
    add_lines_flags(p)
    add_camera_flags(p)
    add_progress_flag(p, "when stderr is a terminal and there are many inputs")
    from runtime.cli.calibrate_ray import add_arguments as add_ray_arguments
    add_ray_arguments(p)
    p.set_defaults(func=run)
