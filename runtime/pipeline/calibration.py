"""The result of calibrating one image: the camera, the horizon, the classified segments.

Conventions (all angles in degrees):

* Pixel coordinates: x right, y down, as LSD gives them (pixel (row i, column j) is
  centred at (j, i)); the principal point is (W/2, H/2), the official normalisation's
  centre (half a pixel off the centre of the pixel grid, which training baked in).
* Camera frame: x right, y down, z forward. ``up`` is the world's up direction in
  that frame (a unit vector, ``up_y < 0`` for any upright camera, |roll| < 90°).
* ``pitch = asin(up_z)``: > 0 when the camera looks up. Equals the Google Street
  View CSV column 3 (pitch).
* ``roll = atan2(up_x, −up_y)`` (the official ``atan(−up_x/up_y)``): the angle of the
  horizon in the image, > 0 when the horizon descends to the right, i.e. the camera
  is rolled counter-clockwise as seen from behind it. It is the **negative** of the
  Google Street View CSV column 4 (roll), as the official decomposition is.
* ``vfov``/``hfov``: FoV across the full image height/width for ``focal_px``.
* ``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]`` (the classical calibrator given a known
  ``principal_point`` puts it there instead, and the horizon and VPs refer to it); ``zenith_vp = K·up``, scaled so its
  third coordinate is 1 (pixels) unless the vanishing point is at infinity (then 0).
* ``horizon``: the line ``a·x + b·y + c = 0`` in pixels with ``a² + b² = 1`` and
  ``b ≥ 0``; ``horizon_points``: its intersections with the left (x = 0) and right
  (x = W) image borders, not clipped to [0, H] (with the top and bottom borders for
  an almost vertical horizon).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from runtime.errors import InvalidOptionError, SofiEdgeError

CLASS_NAMES: tuple[str, ...] = ("other", "vertical", "horizontal")
_COLORS = {0: (150, 150, 150), 1: (60, 200, 60), 2: (255, 140, 40)}   # BGR per class


@dataclass
class Calibration:
    """One image's camera; see the module docstring for every convention."""

    image_size: tuple[int, int]          # (W, H) px
    up: np.ndarray                       # [3] unit, camera frame
    pitch: float
    roll: float
    vfov: float
    hfov: float
    focal_px: float
    K: np.ndarray                        # [3, 3]
    zenith_vp: np.ndarray                # [3] homogeneous px
    horizon: np.ndarray                  # [3] line in px
    horizon_points: np.ndarray           # [2, 2] px
    segments: np.ndarray                 # [K, 4] float32 px, the segments fed to the network, slot order
    line_class: np.ndarray               # [K] int8: 0 other, 1 vertical, 2 horizontal (CLASS_NAMES)
    line_score: np.ndarray               # [K] float32 in [0, 1]
    arch: str = ""
    model_file: str | None = None
    protocol: str = "crop"
    lines_backend: str | None = None     # None when the caller passed the segments in
    engine: str | None = None            # the inference engine that ran the network (None: no network)
    raw: dict[str, np.ndarray] = field(default_factory=dict, repr=False)   # this image's network outputs

    def to_dict(self, include_lines: bool = False) -> dict:
        """JSON-serialisable summary; ``include_lines`` adds every segment with its class and score."""
        counts = np.bincount(self.line_class.astype(np.int64), minlength=3)
        lines = {"backend": self.lines_backend, "count": int(len(self.segments)),
                 "vertical": int(counts[1]), "horizontal": int(counts[2])}
        if include_lines:
            lines["segments"] = np.round(self.segments.astype(np.float64), 3).tolist()
            lines["class"] = [CLASS_NAMES[c] for c in self.line_class]
            lines["score"] = np.round(self.line_score.astype(np.float64), 5).tolist()
        return {
            "pitch": float(self.pitch), "roll": float(self.roll),
            "vfov": float(self.vfov), "hfov": float(self.hfov),
            "focal_px": float(self.focal_px), "K": np.asarray(self.K, float).tolist(),
            "zenith_vp": np.asarray(self.zenith_vp, float).tolist(), "up": np.asarray(self.up, float).tolist(),
            "horizon": np.asarray(self.horizon, float).tolist(),
            "horizon_points": np.asarray(self.horizon_points, float).tolist(),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "model": {"arch": self.arch, "file": self.model_file,
                      **({"engine": self.engine} if self.engine else {})},
            "protocol": self.protocol,
            "lines": lines,
        }

    def draw(self, image: np.ndarray | str | Path) -> np.ndarray:
        """A BGR copy of ``image`` with the segments (grey other, green vertical, orange horizontal),
        the horizon (red), the zenith direction from the principal point (yellow) and the angles."""
        from runtime.pipeline.image import load_bgr

        out = load_bgr(image).copy()
        h, w = out.shape[:2]
        thick = max(1, round(min(w, h) / 400))
        for cls in (0, 2, 1):
            pts = np.round(self.segments[self.line_class == cls]).astype(np.int32).reshape(-1, 2, 1, 2)
            if len(pts):
                cv2.polylines(out, list(pts), False, _COLORS[cls], thick + (cls > 0), cv2.LINE_AA)
        p, q = np.clip(self.horizon_points, -1e6, 1e6)
        ok, a, b = cv2.clipLine((0, 0, w, h), tuple(int(v) for v in np.round(p)), tuple(int(v) for v in np.round(q)))
        if ok:
            cv2.line(out, a, b, (0, 0, 255), 2 * thick + 1, cv2.LINE_AA)
        direction = np.asarray(self.up[:2], float)
        if np.linalg.norm(direction) > 1e-9:
            centre = np.asarray(self.K, float)[:2, 2]          # the principal point (the image centre unless given)
            tip = centre + direction / np.linalg.norm(direction) * 0.25 * min(w, h)
            cv2.arrowedLine(out, tuple(int(v) for v in np.round(centre)), tuple(int(v) for v in np.round(tip)),
                            (0, 220, 255), 2 * thick, cv2.LINE_AA, tipLength=0.15)
        text = f"pitch {self.pitch:+.1f}  roll {self.roll:+.1f}  vfov {self.vfov:.1f}  f {self.focal_px:.0f}px"
        scale = max(0.4, min(w, h) / 900)
        (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        cv2.rectangle(out, (0, 0), (tw + 8, th + base + 8), (0, 0, 0), -1)
        cv2.putText(out, text, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)
        return out


def check_batch_args(images: list, segments: list | None, errors: str) -> None:
    """Shared argument checks of the calibrators' ``calibrate_batch``."""
    if segments is not None and len(segments) != len(images):
        raise InvalidOptionError(f"{len(images)} images but {len(segments)} segment arrays; pass one (or None) "
                                 "per image.")
    if errors not in ("raise", "return"):
        raise InvalidOptionError(f"errors must be 'raise' or 'return', not {errors!r}.")


def per_image(images: list, segments: list | None, errors: str, work: Callable) -> list:
    """``work(image, segments or None)`` for each image, in order: the calibrators' ``calibrate_batch`` loop.

    ``errors="raise"`` stops at the first SofiEdgeError; ``"return"`` puts it in that image's
    slot and goes on, so one bad input never loses the others' results.
    """
    check_batch_args(images, segments, errors)
    results: list = []
    for i, image in enumerate(images):
        try:
            results.append(work(image, None if segments is None else segments[i]))
        except SofiEdgeError as exc:
            if errors == "raise":
                raise
            results.append(exc)
    return results
