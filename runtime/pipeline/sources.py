"""What to calibrate: image files, folders of images (recursively) and videos (every K-th frame).

Shared by ``sofi-edge calibrate`` and collection runs (``runtime.collection``), so both
expand folders the same way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from runtime.errors import ImageReadError

IMAGE_EXTS = frozenset({".jpg", ".jpeg", ".jpe", ".png", ".bmp", ".tif", ".tiff", ".webp", ".jp2",
                        ".pgm", ".ppm", ".pbm", ".pnm"})
VIDEO_EXTS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv"})
# Containers whose frame count is an index (exact); others (MKV, WebM, ...) estimate it from
# the duration, so a shortfall within VIDEO_COUNT_SLACK of the count is not called truncation.
EXACT_COUNT_EXTS = frozenset({".avi", ".mp4", ".mov", ".m4v"})
VIDEO_COUNT_SLACK = 0.02


@dataclass(frozen=True)
class Source:
    """One input: an image file, or a video of which every ``every``-th frame is used."""

    path: Path
    video: bool = False

    def count(self, every: int) -> int:
        if not self.video:
            return 1
        cap = cv2.VideoCapture(str(self.path))
        frames = _count(cap, cv2.CAP_PROP_FRAME_COUNT) if cap.isOpened() else 0
        cap.release()
        return max(1, -(-frames // every))


def _count(cap: cv2.VideoCapture, prop: int) -> int:
    """A container's count or size property as an int ≥ 0 (a NaN, inf or negative value there: 0, unknown)."""
    value = cap.get(prop)
    return int(value) if math.isfinite(value) and value > 0 else 0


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

    cap = cv2.VideoCapture(str(source.path))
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
