"""What to calibrate: image files, folders of images (recursively) and videos (every K-th frame).

Shared by ``sofi-edge calibrate`` and collection runs (``runtime.collection``), so both
expand folders the same way.
"""
from __future__ import annotations

import math
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from runtime.errors import ImageReadError

# Every format OpenCV's wheel decodes, so a folder walk takes what a file argument does (an AVIF is then
# refused by name under a pixel limit, as a file argument is).
IMAGE_EXTS = frozenset({".jpg", ".jpeg", ".jpe", ".png", ".bmp", ".dib", ".tif", ".tiff", ".webp", ".jp2", ".j2k",
                        ".pgm", ".ppm", ".pbm", ".pnm", ".pam", ".pfm", ".gif", ".avif", ".hdr", ".pic", ".ras",
                        ".sr"})
VIDEO_EXTS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"})
# Containers whose frame count is an index (exact); others (MKV, WebM, ...) estimate it from
# the duration, so a shortfall within VIDEO_COUNT_SLACK of the count is not called truncation.
EXACT_COUNT_EXTS = frozenset({".avi", ".mp4", ".mov", ".m4v"})
VIDEO_COUNT_SLACK = 0.02
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def printable(text: str) -> str:
    """``text`` as one line of valid UTF-8: the bytes of a file name that is not UTF-8 (which Python holds
    as surrogates) and control characters (a newline in a name) shown as ``\\xNN``. For messages and keys."""
    try:
        raw = text.encode("utf-8", "surrogateescape")
    except UnicodeEncodeError:                      # a surrogate that no byte of a name gives
        raw = text.encode("utf-8", "backslashreplace")
    shown = raw.decode("utf-8", "backslashreplace")
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", shown)


def is_utf8(name: str) -> bool:
    """Whether ``name`` is UTF-8 text (a file name that is not is held by Python as surrogates)."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def opencv_name(path: Path) -> str:
    """``path`` as OpenCV's functions that take a file name need it: UTF-8 text. A name that is not (bytes
    Python holds as surrogates) crashes OpenCV's binding, so it is an ImageReadError here."""
    name = str(path)
    if not is_utf8(name):
        raise ImageReadError(f"{printable(name)}: its name is not valid UTF-8, which OpenCV cannot open as a "
                             "video; rename the file.")
    return name


def open_video(path: Path) -> cv2.VideoCapture:
    """``path`` opened as a local video file by FFmpeg: a relative name gets "./" in front (FFmpeg reads
    ``cache:a.avi`` or ``2024-05-01T12:30:00.mp4`` as a URL of a protocol, which opened another file or
    none; a name that starts with "./" or "/" is a file), and FFmpeg only (OpenCV's image-sequence reader
    takes ``j%d.avi`` as a pattern of other files)."""
    name = opencv_name(path)
    return cv2.VideoCapture(name if path.is_absolute() else os.path.join(".", name), cv2.CAP_FFMPEG)


@dataclass(frozen=True)
class Source:
    """One input: an image file, or a video of which every ``every``-th frame is used."""

    path: Path
    video: bool = False

    def count(self, every: int) -> int:
        if not self.video:
            return 1
        try:
            cap = open_video(self.path)
        except ImageReadError:                      # frames() says so
            return 1
        frames = _count(cap, cv2.CAP_PROP_FRAME_COUNT) if cap.isOpened() else 0
        cap.release()
        return max(1, -(-frames // every))


def _count(cap: cv2.VideoCapture, prop: int) -> int:
    """A container's count or size property as an int ≥ 0 (a NaN, inf or negative value there: 0, unknown)."""
    value = cap.get(prop)
    return int(value) if math.isfinite(value) and value > 0 else 0


def expand_inputs(paths: list[str]) -> tuple[list[Source], list[tuple[str, str]]]:
    """Sources from files and folders (recursively, image types only), and ``(path, why)`` for bad paths:
    missing ones, empty folders, and folders or names the system cannot read (too long, no permission)."""
    sources, bad = [], []
    for raw in paths:
        path = Path(raw)
        try:
            is_dir, is_file = path.is_dir(), path.is_file()
        except OSError as exc:                      # e.g. a name longer than the system's limit
            bad.append((raw, _why(exc)))
            continue
        if is_dir:
            found, unreadable = _images_under(path)
            bad.extend(unreadable)
            if not found and not unreadable:
                bad.append((raw, f"folder has no image files ({', '.join(sorted(IMAGE_EXTS))})"))
            sources.extend(Source(p) for p in found)
        elif is_file:
            sources.append(Source(path, video=path.suffix.lower() in VIDEO_EXTS))
        elif os.path.lexists(path):                 # a FIFO, a device, a dangling link: never opened
            bad.append((raw, "not a regular file or folder (a pipe, a device or a broken link?)"))
        else:
            bad.append((raw, "no such file or folder"))
    return sources, bad


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _images_under(folder: Path) -> tuple[list[Path], list[tuple[str, str]]]:
    """Image files under ``folder``, sorted, and ``(path, why)`` for the subfolders that cannot be read and the
    entries named as images that are no file to read (a FIFO, a broken or looping link), sorted. Walked
    with a stack, not recursion (a tree 1500 folders deep raised RecursionError), into real folders only
    (a symlinked folder can loop back); a file may be a symlink to one."""
    found, unreadable, stack = [], [], [folder]
    while stack:
        here = stack.pop()
        try:
            with os.scandir(here) as entries:
                listed = list(entries)
        except OSError as exc:
            unreadable.append((str(here), f"folder cannot be read ({_why(exc)}); its images are skipped"))
            continue
        for entry in listed:
            try:
                if entry.is_dir(follow_symlinks=False):
                    stack.append(Path(entry.path))
                    continue
            except OSError:                         # a name too long to stat: no folder to walk
                continue
            if Path(entry.name).suffix.lower() not in IMAGE_EXTS:
                continue
            # Named as an image but none to read: said, not dropped (it got no row and no message).
            try:
                mode = os.stat(entry.path).st_mode
            except OSError as exc:
                unreadable.append((entry.path, f"cannot be read ({_why(exc)}: a broken or looping link?)"))
                continue
            if stat.S_ISREG(mode):
                found.append(Path(entry.path))
            else:
                unreadable.append((entry.path, "not a regular file (a pipe, a device or a link to a folder?)"))
    return sorted(found), sorted(unreadable)


def _missing_frames(path: Path, read: int, declared: int) -> bool:
    """Whether ``read`` frames fall short of the ``declared`` count by more than the container's slack."""
    slack = 0 if path.suffix.lower() in EXACT_COUNT_EXTS else int(declared * VIDEO_COUNT_SLACK) + 1
    return declared > 0 and read < declared - slack


def frames(source: Source, every: int,
           max_pixels: int | None = None) -> Iterator[tuple[int | None, np.ndarray | Path]]:
    """``(frame index or None, image or path)`` items of a source.

    A video whose frames exceed ``max_pixels`` is refused before its first frame is decoded;
    one that ends before the frame count its container declares (truncated, corrupt) yields the
    frames it has, then raises ImageReadError saying how many were read.
    """
    if not source.video:
        yield None, source.path
        return
    from runtime.pipeline.image import check_pixels

    cap = open_video(source.path)
    if not cap.isOpened():
        raise ImageReadError(f"{source.path}: OpenCV cannot open this video; check the file or convert it to MP4.")
    try:
        width, height = _count(cap, cv2.CAP_PROP_FRAME_WIDTH), _count(cap, cv2.CAP_PROP_FRAME_HEIGHT)
        check_pixels(width, height, max_pixels, f"{source.path}: each video frame")
        declared = _count(cap, cv2.CAP_PROP_FRAME_COUNT)
        index = 0
        while cap.grab():
            if index % every == 0:
                ok, frame = cap.retrieve()
                if ok:
                    yield index, frame
            index += 1
        if index == 0:
            raise ImageReadError(f"{source.path}: the video has no decodable frame.")
        if _missing_frames(source.path, index, declared):
            raise ImageReadError(f"{source.path}: the video is truncated or corrupt: {index} of the {declared} "
                                 "frames its container declares could be read")
    finally:
        cap.release()
