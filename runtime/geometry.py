"""Pinhole-camera helpers shared by the decoders, the classical calibrator and evaluation.

Angles in radians; ``extent`` is the pixel length a field of view spans (an image's
width, height or short side). A normalised focal ``f_n`` is ``focal_from_fov(fov, 2)``.
"""
from __future__ import annotations

import math

import numpy as np


def focal_from_fov(fov: float, extent: float) -> float:
    """Focal length (px) for which ``extent`` px span the field of view ``fov``: ``(extent/2)/tan(fov/2)``."""
    return extent / 2 / math.tan(fov / 2)


def fov_from_focal(focal: float, extent: float) -> float:
    """Field of view spanned by ``extent`` px at focal length ``focal`` px: ``2·atan(extent/(2·focal))``."""
    return 2 * math.atan(extent / (2 * focal))


def intrinsics(focal: float, width: float, height: float) -> np.ndarray:
    """``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]`` (square pixels, principal point at the centre)."""
    return np.array([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])


def pixel_points(p: np.ndarray) -> np.ndarray:
    """Homogeneous points ``[3]`` or ``[N, 3]`` scaled to ``(x, y, 1)``, or to unit directions ``(dx, dy, 0)``
    at infinity (``|p₃| ≤ 1e-12·‖p‖``); the zero vector gives NaNs."""
    p = np.asarray(p, dtype=np.float64)
    rows = np.atleast_2d(p)
    out = np.full_like(rows, np.nan)
    finite = np.abs(rows[:, 2]) > 1e-12 * np.linalg.norm(rows, axis=1)
    out[finite] = rows[finite] / rows[finite, 2:3]
    planar = np.linalg.norm(rows[:, :2], axis=1)
    far = ~finite & (planar > 0)
    out[far, :2] = rows[far, :2] / planar[far, None]
    out[far, 2] = 0.0
    return out[0] if p.ndim == 1 else out
