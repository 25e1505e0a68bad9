"""Manhattan-world test scenes for the classical calibrator: camera frames, projected and random segments."""
from __future__ import annotations

import math

import numpy as np

from tests.support.runtime_models import csv_up

BLANK = np.zeros((480, 640, 3), np.uint8)


def manhattan_frame(pitch: float, roll_csv: float, yaw: float) -> np.ndarray:
    """Rows: world up and two horizontal directions in the camera frame (x right, y down, z forward)."""
    up = csv_up(pitch, roll_csv)
    forward = np.array([0.0, 0.0, 1.0]) - up[2] * up
    forward /= np.linalg.norm(forward)
    right = np.cross(up, forward)
    c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    return np.stack([up, c * forward + s * right, -s * forward + c * right])


def project_segments(frame: np.ndarray, focal: float, width: int, height: int, per_direction: int = 40,
                     noise_px: float = 0.0, seed: int = 0,
                     principal_point: tuple[float, float] | None = None) -> np.ndarray:
    """``[M, 4]`` px segments of 3D lines along each row of ``frame``, seen by a pinhole camera at the origin
    (principal point at the image centre unless given, px)."""
    rng = np.random.default_rng(seed)
    cx, cy = principal_point if principal_point is not None else (width / 2, height / 2)
    K = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1.0]])
    out = []
    for d in frame:
        start = rng.uniform([-8, -8, 4], [8, 8, 25], (20 * per_direction, 3))
        length = rng.uniform(1.0, 4.0, (len(start), 1))
        ends = np.stack([start, start + length * d], axis=1)               # [S, 2, 3]
        front = (ends[:, :, 2] > 0.5).all(axis=1)
        px = ends[front] @ K.T
        px = px[..., :2] / px[..., 2:]
        inside = ((px >= 0) & (px <= (width, height))).all(axis=(1, 2))
        px = px[inside].reshape(-1, 4)
        px = px[np.hypot(px[:, 2] - px[:, 0], px[:, 3] - px[:, 1]) > 25][:per_direction]
        assert len(px) == per_direction, "scene too small for the requested segments"
        out.append(px)
    segs = np.concatenate(out)
    return segs + rng.normal(0.0, noise_px, segs.shape) if noise_px else segs


def random_segments(n: int, width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """``[n, 4]`` segments of uniformly random position, direction and length 15–80 px: no structure."""
    rng = np.random.default_rng(seed)
    p = rng.uniform([0, 0], [width, height], (n, 2))
    a = rng.uniform(0, math.pi, n)
    length = rng.uniform(15, 80, (n, 1))
    return np.concatenate([p, p + length * np.stack([np.cos(a), np.sin(a)], axis=1)], axis=1)
