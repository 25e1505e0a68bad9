"""``sofi-edge calibrate``: calibrate image files, folders and videos with an exported model."""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from runtime.errors import ImageReadError, SofiEdgeError

IMAGE_EXTS = frozenset({".jpg", ".jpeg", ".jpe", ".png", ".bmp", ".tif", ".tiff", ".webp", ".jp2",
                        ".pgm", ".ppm", ".pbm", ".pnm"})
VIDEO_EXTS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"})
PROGRESS_MIN_ITEMS = 10      # below this, a progress bar is noise


@dataclass(frozen=True)
class Source:
    """One input: an image file, or a video of which every ``every``-th frame is used."""

    path: Path
    video: bool = False

    def count(self, every: int) -> int:
        if not self.video:
            return 1
        cap = cv2.VideoCapture(str(self.path))
        frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        cap.release()
        return max(1, -(-frames // every))


def expand_inputs(paths: list[str]) -> tuple[list[Source], list[tuple[str, str]]]:
    """Sources from files and folders (recursively, image types only), and ``(path, why)`` for bad paths."""
    sources, bad = [], []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            found = sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
            if not found:
                bad.append((raw, f"folder has no image files ({', '.join(sorted(IMAGE_EXTS))})"))
            sources.extend(Source(p) for p in found)
        elif path.is_file():
            sources.append(Source(path, video=path.suffix.lower() in VIDEO_EXTS))
        else:
            bad.append((raw, "no such file or folder"))
    return sources, bad


def frames(source: Source, every: int) -> Iterator[tuple[int | None, np.ndarray | Path]]:
    """``(frame index or None, image or path)`` items of a source."""
    if not source.video:
        yield None, source.path
        return
    cap = cv2.VideoCapture(str(source.path))
    if not cap.isOpened():
        raise ImageReadError(f"{source.path}: OpenCV cannot open this video; check the file or convert it to MP4.")
    try:
        index = 0
        while cap.grab():
            if index % every == 0:
                ok, frame = cap.retrieve()
                if ok:
                    yield index, frame
            index += 1
        if index == 0:
            raise ImageReadError(f"{source.path}: the video has no decodable frame.")
    finally:
        cap.release()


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


def _row(name: str, d: dict) -> str:
    lines = d["lines"]
    return (f"{d['pitch']:+8.2f} {d['roll']:+8.2f} {d['vfov']:7.2f} {d['hfov']:7.2f} {d['focal_px']:9.1f} "
            f"{lines['count']:5d} {lines['vertical']:4d} {lines['horizontal']:4d}  {name}")


TABLE_HEADER = f"{'pitch':>8} {'roll':>8} {'vfov':>7} {'hfov':>7} {'focal_px':>9} {'lines':>5} {'vert':>4} {'hor':>4}  input"


class DrawWriter:
    """Writes annotated images to a folder under unique names."""

    def __init__(self, folder: str | None) -> None:
        self.folder = Path(folder) if folder else None
        self.used: set[str] = set()
        if self.folder:
            self.folder.mkdir(parents=True, exist_ok=True)

    def write(self, source: Source, frame: int | None, image, cal) -> None:
        if not self.folder:
            return
        stem = source.path.stem if frame is None else f"{source.path.stem}_f{frame:06d}"
        name, n = f"{stem}.jpg", 1
        while name in self.used:
            n += 1
            name = f"{stem}_{n}.jpg"
        self.used.add(name)
        if not cv2.imwrite(str(self.folder / name), cal.draw(image)):
            raise ImageReadError(f"cannot write {self.folder / name}; check the --draw folder.")


def run(args: argparse.Namespace) -> int:
    from runtime.pipeline.calibrator import Calibrator
    from runtime.pipeline.image import load_bgr

    prog = "sofi-edge calibrate"
    from runtime.cli import calibrate_ray
    if calibrate_ray.wants_ray(args):
        return calibrate_ray.run(args)
    if args.every < 1:
        print(f"{prog}: error: --every must be >= 1", file=sys.stderr)
        return 2
    try:
        if args.model in (None, "classical"):
            from runtime.classical.calibrator import ClassicalCalibrator
            # Per image, "no reliable vanishing points" is then reported and skipped like any failure.
            calibrator = ClassicalCalibrator(lines=args.lines, on_unreliable="raise")
        else:
            calibrator = Calibrator(args.model, args.provider, args.threads, protocol=args.protocol,
                                    selection=args.selection, seed=args.seed, lines=args.lines,
                                    engine=args.engine)
            print(f"{prog}: engine {calibrator.engine} ({calibrator.engine_reason})", file=sys.stderr)
    except SofiEdgeError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    sources, bad = expand_inputs(args.paths)
    for path, why in bad:
        print(f"{prog}: {path}: {why}; skipped", file=sys.stderr)
    total = sum(s.count(args.every) for s in sources)
    show = args.progress if args.progress is not None else (sys.stderr.isatty() and total >= PROGRESS_MIN_ITEMS)
    progress = Progress(total, show)
    drawer = DrawWriter(args.draw)
    failed, done = len(bad), 0
    if not args.json:
        print(TABLE_HEADER, flush=True)

    def emit(text: str) -> None:
        progress.clear()
        print(text, flush=True)
        progress.draw()

    def report(name: str, exc: Exception) -> None:
        progress.clear()
        text = str(exc) if str(exc).startswith(name) else f"{name}: {exc}"
        print(f"{prog}: {text.rstrip('.')}; skipped", file=sys.stderr, flush=True)
        progress.draw()

    for source in sources:
        try:
            for frame, image in frames(source, args.every):
                name = str(source.path) if frame is None else f"{source.path}#{frame}"
                try:
                    bgr = load_bgr(image)
                    cal = calibrator.calibrate(bgr)
                    drawer.write(source, frame, bgr, cal)
                except (SofiEdgeError, cv2.error, OSError, ValueError) as exc:
                    failed += 1
                    report(name, exc)
                else:
                    done += 1
                    d = cal.to_dict(include_lines=args.include_lines)
                    if args.json:
                        head = {"input": str(source.path)} | ({} if frame is None else {"frame": frame})
                        emit(json.dumps(head | d))
                    else:
                        emit(_row(name, d))
                progress.step(name)
        except SofiEdgeError as exc:
            failed += 1
            report(str(source.path), exc)
    progress.clear()
    if failed:
        print(f"{prog}: {failed} input(s) failed, {done} calibrated", file=sys.stderr)
    return 1 if failed else 0


def add_engine_argument(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--engine`` (shared by calibrate, eval and bench)."""
    from runtime.engines import ENGINE_CHOICES

    parser.add_argument("--engine", choices=ENGINE_CHOICES, default="auto",
                        help=help or "inference engine: auto (OpenVINO when installed and able to read the model, "
                                     "else onnxruntime; see docs/engines.md), onnxruntime, or openvino (the "
                                     "openvino extra)")


def register(subparsers) -> None:
    from runtime.pipeline.image import PROTOCOLS
    from runtime.pipeline.lines import BACKENDS
    from runtime.pipeline.queries import SELECTIONS
    from runtime.pipeline.session import PROVIDER_CHOICES

    p = subparsers.add_parser(
        "calibrate", help="estimate pitch, roll, FoV and horizon of images and videos",
        description="Calibrate images, folders of images (recursively) and videos (every K-th frame) with an "
                    "ONNX model written by `sofi-edge export`, or without weights from vanishing points (the "
                    "default). Angles in degrees; see the README for the sign conventions. Unreadable inputs are reported and skipped; the exit status is 1 if any failed.")
    p.add_argument("paths", nargs="+", metavar="PATH", help="image files, folders or video files")
    p.add_argument("--model", default=None, metavar="MODEL.onnx",
                   help="exported model, or 'classical' (the default: weight-free vanishing points)")
    p.add_argument("--json", action="store_true", help="one JSON object per image on stdout (else a table)")
    p.add_argument("--include-lines", action="store_true", help="with --json: every segment with class and score")
    p.add_argument("--draw", metavar="OUT_DIR", help="write images annotated with horizon, zenith and lines")
    p.add_argument("--threads", type=int, metavar="N", help="onnxruntime intra-op threads")
    p.add_argument("--provider", choices=PROVIDER_CHOICES, default="auto",
                   help="auto: CUDA when onnxruntime-gpu sees a GPU, else CPU")
    add_engine_argument(p)
    p.add_argument("--every", type=int, default=1, metavar="K", help="videos: use every K-th frame (default 1)")
    p.add_argument("--protocol", choices=PROTOCOLS, default="crop",
                   help="crop: centre square for the network (official HLW protocol, default); resize: stretch")
    p.add_argument("--lines", choices=("auto",) + BACKENDS, default="auto", help="line-detector backend")
    p.add_argument("--selection", choices=SELECTIONS, default="longest",
                   help="longest: the 512 longest segments (default); official: 512 drawn by length from --seed")
    p.add_argument("--seed", type=int, default=0, help="seed of --selection official")
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar on stderr (default: when stderr is a terminal and there are many inputs)")
    from runtime.cli.calibrate_ray import add_arguments as add_ray_arguments
    add_ray_arguments(p)
    p.set_defaults(func=run)
