"""Synthetic Manhattan-world scenes — streets, or rooms and corridors seen from inside — with exact camera
ground truth.

A scene is built in 3-D and projected with a pinhole camera; nothing about the
ground truth is estimated from the image.

World frame: x across the street (or room), y **down**, z along it; the ground (floor) is
the plane y = 0 and the camera stands at ``(x, −height, 0)``. The Manhattan
directions are the world axes. Camera frame and pixels follow ``runtime.pipeline.calibration``
(x right, y down, z forward; the image spans [0, W] × [0, H], pixel centres at +0.5).

Camera: ``R = Rz(−roll)·Rx(−pitch)·Ry(yaw)`` (world → camera) with the Google Street
View CSV ``pitch`` and ``roll`` (degrees), so ``R·(0, −1, 0)`` — world up in the
camera — is the official ground-truth ``up = (−sin r·cos p, −cos r·cos p, sin p)``;
``K = [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]`` with ``f = (W/2)/tan(hfov/2)``. Hence
the zenith VP is ``K·up``, the horizontal VPs are ``K·R·e_x`` and ``K·R·e_z`` and the
horizon is ``K⁻ᵀ·up``: exact by construction (``tests/test_synth.py`` checks them
against the projected scene edges and the rendered pixels).

Rendering: painter's order (streets: far to near, a valid order for that layout, see
``build_scene``; rooms: each face, then its decals, see ``build_room``), polygons clipped against the
scene's near plane, rasterised with
``cv2.fillPoly`` at ``SUPERSAMPLE``× resolution and area-averaged (anti-aliasing with
sub-pixel-exact edges), composited over an analytic sky/ground background, then
texture and noise. ``write_dataset`` writes the Google Street View layout.
"""
from __future__ import annotations

import io
import json
import math
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from runtime.errors import InvalidOptionError
from runtime.pipeline.files import replace_file
from runtime.pipeline.limits import is_integer
from runtime.geometry import focal_from_fov, fov_from_focal

SUPERSAMPLE = 4          # rasterisation resolution factor
FILL_SHIFT = 4           # fractional bits of the fillPoly coordinates
ERODE_PX = 0.45          # hi-res px: cv2's plain fill grows a polygon by about ½ px; 0.45 measured unbiased
NEAR = 0.25              # m; streets: no visible geometry is this close (the camera is ≥ 1 m from every surface)
ROOM_NEAR = 0.02         # m; rooms: surfaces 0.6 m away are seen up to 88° off the axis (tall, wide frames)
MIN_AREA_PX = 0.02       # projected polygons smaller than this (low-res px²) are not drawn
MIN_SEGMENTS = 12        # the official loaders assert more than 10 segments per image
JPEG_QUALITY = 92
ROAD_HALF_MIN = 4.0      # m; the camera stands within 1 m of the road's narrowest half-width
RETRY_STRIDE = 1_000_003  # image i's k-th retry is sample index i + k·RETRY_STRIDE
CSV_NAME = "synthetic.csv"
META_NAME = "synthetic.json"
UP_WORLD = np.array([0.0, -1.0, 0.0])


# --------------------------------------------------------------------------- camera

def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


@dataclass(frozen=True)
class SynthCamera:
    """A pinhole camera in the street; angles in degrees (pitch/roll: GSV CSV convention)."""

    width: int
    height: int
    pitch: float
    roll: float
    hfov: float                      # across the full width (GSV CSV column 2)
    yaw: float
    position: tuple[float, float, float]     # world, y down (camera height = −position[1])

    @property
    def focal_px(self) -> float:
        return focal_from_fov(math.radians(self.hfov), self.width)

    @property
    def vfov(self) -> float:
        return math.degrees(fov_from_focal(self.focal_px, self.height))

    @property
    def K(self) -> np.ndarray:
        f = self.focal_px
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])

    @property
    def R(self) -> np.ndarray:
        """World → camera rotation ``[3, 3]``."""
        return rot_z(-math.radians(self.roll)) @ rot_x(-math.radians(self.pitch)) @ rot_y(math.radians(self.yaw))

    @property
    def up(self) -> np.ndarray:
        """World up in the camera frame ``[3]`` (unit)."""
        return self.R @ UP_WORLD

    @property
    def zenith_vp(self) -> np.ndarray:
        """Homogeneous pixel zenith VP ``K·up`` ``[3]``."""
        return self.K @ self.up

    @property
    def horizontal_vps(self) -> np.ndarray:
        """Homogeneous pixel VPs ``[2, 3]`` of the world x (across) and z (along the street) directions."""
        return (self.K @ self.R[:, [0, 2]]).T

    @property
    def horizon(self) -> np.ndarray:
        """Pixel line ``K⁻ᵀ·up`` ``[3]``: positive on the sky side."""
        return np.linalg.inv(self.K).T @ self.up

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points ``[..., 3]`` → camera coordinates ``[..., 3]``."""
        return (np.asarray(points, float) - np.asarray(self.position)) @ self.R.T

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points ``[..., 3]`` (in front of the camera) → pixels ``[..., 2]``."""
        pc = self.to_camera(points)
        f = self.focal_px
        return np.stack([f * pc[..., 0] / pc[..., 2] + self.width / 2,
                         f * pc[..., 1] / pc[..., 2] + self.height / 2], axis=-1)


@dataclass(frozen=True)
class SynthRanges:
    """Uniform sampling ranges (degrees, metres) of the random cameras; a range with equal ends is a fixed
    value. Checked against ``RANGE_LIMITS`` (InvalidOptionError)."""

    pitch: tuple[float, float] = (-25.0, 25.0)
    roll: tuple[float, float] = (-15.0, 15.0)
    hfov: tuple[float, float] = (45.0, 100.0)
    yaw: tuple[float, float] = (0.0, 360.0)
    camera_height: tuple[float, float] = (1.2, 3.5)
    room_camera_height: tuple[float, float] = (1.1, 1.9)    # indoors: hand-held

    def __post_init__(self) -> None:
        for name, (lo_limit, hi_limit) in RANGE_LIMITS.items():
            value = getattr(self, name)
            try:
                if isinstance(value, (str, bytes)):       # "19" would split into (1, 9)
                    raise TypeError
                lo, hi = (float(v) for v in value)
            except (TypeError, ValueError):
                raise InvalidOptionError(f"SynthRanges.{name} must be two numbers (low, high), got {value!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi) and lo_limit <= lo <= hi <= hi_limit):
                shown = f"{lo:g}" if lo == hi else f"{lo:g} to {hi:g}"
                raise InvalidOptionError(f"SynthRanges.{name} must lie within [{lo_limit:g}, {hi_limit:g}], low "
                                         f"<= high; got {shown}")
            object.__setattr__(self, name, (lo, hi))


# What the renders were built and tested for: the calibrators' |pitch|, |roll| < 45°, the FoVs whose rooms
# clip cleanly (up to a 1:3 portrait frame at 100°). The rest only bound nonsense: a yaw is any angle
# (one or two turns), a camera stands above the ground and below the street's 20 m façades (a room's
# ceiling is raised to clear it by ROOM_MARGIN).
RANGE_LIMITS: dict[str, tuple[float, float]] = {
    "pitch": (-45.0, 45.0), "roll": (-45.0, 45.0), "hfov": (10.0, 100.0), "yaw": (-360.0, 720.0),
    "camera_height": (0.5, 20.0), "room_camera_height": (0.5, 3.0)}


# --------------------------------------------------------------------------- scene

@dataclass
class Scene:
    """Axis-aligned 3-D rectangles in painter's order (drawn first to last)."""

    quads: np.ndarray        # [N, 4, 3] world corners, in order around the rectangle
    colors: np.ndarray       # [N, 3] uint8 BGR
    normals: np.ndarray      # [N, 3] outward unit normal (the side that can be seen)
    boxes: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # x0, x1, z0, z1, height
    near: float = NEAR       # m; the clipping plane (no visible geometry nearer)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Every quad edge ``[4N, 2, 3]`` and its world axis ``[4N]`` (0 x, 1 y, 2 z)."""
        a = self.quads
        e = np.stack([a, np.roll(a, -1, axis=1)], axis=2).reshape(-1, 2, 3)
        return e, np.argmax(np.abs(e[:, 1] - e[:, 0]), axis=1)


class _SceneBuilder:
    """Accumulates rectangles (``rects``: corners, two edge vectors, a normal and colours)."""

    def __init__(self) -> None:
        self.quads: list[np.ndarray] = []
        self.colors: list[np.ndarray] = []
        self.normals: list[np.ndarray] = []

    def rects(self, origin: np.ndarray, du: np.ndarray, dv: np.ndarray, normal: np.ndarray, colors: np.ndarray) -> None:
        """Rectangles ``origin[i] + [0,1]·du[i] + [0,1]·dv[i]`` (arrays ``[M, 3]``, colours ``[M, 3]``)."""
        o = np.atleast_2d(origin).astype(float)
        du, dv = np.broadcast_to(du, o.shape), np.broadcast_to(dv, o.shape)
        self.quads.append(np.stack([o, o + du, o + du + dv, o + dv], axis=1))
        self.colors.append(np.broadcast_to(np.asarray(colors, float).reshape(-1, 3), o.shape))
        self.normals.append(np.broadcast_to(np.asarray(normal, float), o.shape))

    def scene(self, boxes, near: float = NEAR) -> Scene:
        return Scene(np.concatenate(self.quads), np.clip(np.concatenate(self.colors), 0, 255).astype(np.uint8),
                     np.concatenate(self.normals), boxes, near)


_FACADE_COLORS = np.array([[60, 70, 150], [80, 100, 170], [150, 170, 190], [190, 200, 210], [120, 130, 140],
                           [70, 90, 120], [170, 190, 215], [100, 110, 110], [210, 215, 220], [90, 120, 160]], float)


def _jitter(rng: np.random.Generator, color, amount: float) -> np.ndarray:
    return np.asarray(color, float) + rng.uniform(-amount, amount, 3)


def _facade(b: _SceneBuilder, rng: np.random.Generator, corner: np.ndarray, axis: np.ndarray, width: float,
            height: float, normal: np.ndarray, color: np.ndarray) -> None:
    """One wall: the face, storey bands, a window grid (frames, then glass) and doors."""
    up = UP_WORLD * height
    b.rects(corner, axis * width, up, normal, color)
    floor_h = rng.uniform(2.9, 4.2)
    floors = int(height // floor_h)
    win_w, win_h = rng.uniform(0.8, 2.2), rng.uniform(1.1, 2.2)
    step = win_w + rng.uniform(0.7, 3.0)
    cols = int((width - 1.0) // step)
    if rng.random() < 0.5 and floors > 1:       # storey bands
        band = rng.uniform(0.15, 0.4)
        k = np.arange(1, floors)
        b.rects(corner[None] + UP_WORLD[None] * (k * floor_h)[:, None], axis * width, UP_WORLD * band,
                normal, _jitter(rng, color * rng.uniform(0.75, 1.2), 10))
    if cols >= 1 and floors > 1:
        u0 = (width - (cols - 1) * step - win_w) / 2
        uu, ff = np.meshgrid(u0 + step * np.arange(cols), np.arange(1, floors))
        sill = rng.uniform(0.6, max(0.61, floor_h - win_h - 0.3))
        origins = corner[None] + axis[None] * uu.reshape(-1, 1) + UP_WORLD[None] * (ff.reshape(-1, 1) * floor_h + sill)
        if rng.random() < 0.7:                  # frames
            fw = rng.uniform(0.06, 0.15)
            frame = rng.choice([[235, 235, 235], [40, 40, 45], color * 0.6])
            b.rects(origins - axis * fw - UP_WORLD * fw, axis * (win_w + 2 * fw), UP_WORLD * (win_h + 2 * fw),
                    normal, _jitter(rng, frame, 8))
        palette = np.array([[70, 55, 45], [95, 80, 60], [140, 120, 100], [60, 150, 190]], float)
        pick = rng.choice(len(palette), size=len(origins), p=[0.4, 0.3, 0.2, 0.1])
        order = np.argsort(pick, kind="stable")   # windows never overlap: group them by colour
        b.rects(origins[order], axis * win_w, UP_WORLD * win_h, normal, palette[pick[order]])
    doors = rng.integers(0, 3) if width > 4 else 0
    if doors:
        dw, dh = rng.uniform(0.9, 1.8), rng.uniform(2.0, 2.6)
        du = rng.uniform(0.5, max(0.51, width - dw - 0.5), doors)
        b.rects(corner[None] + axis[None] * du[:, None], axis * dw, UP_WORLD * dh, normal,
                _jitter(rng, rng.choice([[30, 40, 60], [60, 80, 110], [40, 40, 40]]), 10))


def _box(b: _SceneBuilder, rng: np.random.Generator, x0: float, x1: float, z0: float, z1: float, height: float,
         eye: np.ndarray, color: np.ndarray, sun: np.ndarray) -> None:
    """The walls of a box standing on the ground that face the camera ``eye``, with their decals."""
    walls = (  # corner (at ground), horizontal axis, width, outward normal
        (np.array([x0, 0, z0]), np.array([1.0, 0, 0]), x1 - x0, np.array([0, 0, -1.0])),
        (np.array([x1, 0, z1]), np.array([-1.0, 0, 0]), x1 - x0, np.array([0, 0, 1.0])),
        (np.array([x0, 0, z1]), np.array([0, 0, -1.0]), z1 - z0, np.array([-1.0, 0, 0])),
        (np.array([x1, 0, z0]), np.array([0, 0, 1.0]), z1 - z0, np.array([1.0, 0, 0])),
    )
    for corner, axis, width, normal in walls:
        if normal @ (eye - corner) <= 0:        # back face: never visible
            continue
        shade = 0.62 + 0.38 * max(0.0, float(normal @ sun))
        _facade(b, rng, corner, axis, width, height, normal, color * shade)


def build_scene(rng: np.random.Generator, eye: np.ndarray) -> Scene:
    """A random street (along z) with buildings on both sides and at both ends, for a camera at ``eye``.

    Painter's order: every pair of boxes is separated by a plane x = const (across
    the street, or front row vs. back row) or z = const (along a row), and the
    camera stands in the street. Across an x-plane only the box on the camera's side
    can hide the other, so the back row and the end walls go first; along a row the
    box nearer in z hides the farther one, so each group is sorted by the z-gap to
    the camera, far to near. Ground decals are coplanar and go before everything.
    """
    b = _SceneBuilder()
    half = rng.uniform(ROAD_HALF_MIN, 11.0)         # road half-width
    walk = rng.uniform(1.5, 4.5)
    front = half + walk                             # facade line
    zend = rng.uniform(60.0, 220.0)
    ez = eye[2]
    asphalt = _jitter(rng, [75, 78, 80], 12)
    pavement = _jitter(rng, [150, 155, 160], 20)
    # Ground decals: pavements, road, cross streets, markings.
    for side in (-1.0, 1.0):
        x_in, x_out = side * half, side * (front + 40.0)
        b.rects(np.array([min(x_in, x_out), 0, -zend - 40]), np.array([abs(x_out - x_in), 0, 0]),
                np.array([0, 0, 2 * zend + 80]), UP_WORLD, pavement)
    b.rects(np.array([-half, 0, -zend - 40]), np.array([2 * half, 0, 0]), np.array([0, 0, 2 * zend + 80]),
            UP_WORLD, asphalt)
    gaps, rows = [], []
    for side in (-1.0, 1.0):
        z = -zend
        while z < zend - 4:
            if rng.random() < 0.12:
                w = rng.uniform(8.0, 16.0)
                gaps.append((z, min(z + w, zend)))
            else:
                w = min(rng.uniform(7.0, 30.0), zend - z)
                setback = rng.uniform(0.0, 1.5) if rng.random() < 0.4 else 0.0
                depth = rng.uniform(8.0, 25.0)
                xa, xb = front + setback, front + setback + depth
                x0, x1 = (xa, xb) if side > 0 else (-xb, -xa)
                rows.append((1, x0, x1, z, z + w, rng.uniform(6.0, 45.0)))
                if rng.random() < 0.5:          # a taller building behind
                    xa, xb = front + 30.0, front + 30.0 + rng.uniform(10, 30)
                    x0b, x1b = (xa, xb) if side > 0 else (-xb, -xa)
                    rows.append((0, x0b, x1b, z, z + w, rng.uniform(25.0, 90.0)))
            z += w
    for z0, z1 in gaps:
        b.rects(np.array([-front - 60, 0, z0]), np.array([2 * front + 120, 0, 0]), np.array([0, 0, z1 - z0]),
                UP_WORLD, asphalt * rng.uniform(0.9, 1.1))
        stripes = np.arange(-half + 0.5, half - 0.5, 1.1)
        b.rects(np.stack([stripes, np.zeros_like(stripes), np.full_like(stripes, z0 - 3.5)], 1),
                np.array([0.55, 0, 0]), np.array([0, 0, 3.0]), UP_WORLD, [225, 225, 225])
    dash, gap = rng.uniform(2.0, 4.0), rng.uniform(3.0, 8.0)
    zs = np.arange(-zend, zend, dash + gap)
    line_color = [40, 200, 230] if rng.random() < 0.4 else [225, 225, 225]
    b.rects(np.stack([np.full_like(zs, -0.07), np.zeros_like(zs), zs], 1), np.array([0.14, 0, 0]),
            np.array([0, 0, dash]), UP_WORLD, line_color)
    for side in (-1.0, 1.0):
        b.rects(np.array([side * (half - 0.35) - 0.07, 0, -zend]), np.array([0.14, 0, 0]),
                np.array([0, 0, 2 * zend]), UP_WORLD, [215, 215, 215])
    # Buildings: end walls, back row, front row; far to near within each group.
    ends = [(-1, -front - 45, front + 45, zend, zend + 15, rng.uniform(10, 60)),
            (-1, -front - 45, front + 45, -zend - 15, -zend, rng.uniform(10, 60))]
    boxes = sorted(ends + rows, key=lambda r: (r[0], -max(0.0, r[3] - ez, ez - r[4])))
    sun = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), 0.0, math.sin(a)])
    for _, x0, x1, z0, z1, height in boxes:
        color = _jitter(rng, _FACADE_COLORS[rng.integers(len(_FACADE_COLORS))], 18)
        _box(b, rng, x0, x1, z0, z1, height, eye, color, sun)
    return b.scene([r[1:] for r in boxes])


@dataclass(frozen=True)
class Room:
    """A closed box room (or corridor) around the camera: ``|x| ≤ half_x``, ``z0 ≤ z ≤ z1``, the floor at
    y = 0 and the ceiling at y = −height (y down)."""

    half_x: float
    z0: float
    z1: float
    height: float


ROOM_MARGIN = 0.6        # m; the camera's least distance from a room's walls and ceiling


def random_room(rng: np.random.Generator) -> tuple[Room, bool]:
    """The extents of a room or, one time in three, a corridor (its ceiling is set with the camera)."""
    corridor = bool(rng.random() < 1 / 3)
    width = rng.uniform(1.8, 3.2) if corridor else rng.uniform(3.0, 9.0)
    length = rng.uniform(10.0, 40.0) if corridor else rng.uniform(3.0, 12.0)
    z0 = -rng.uniform(ROOM_MARGIN, length - ROOM_MARGIN)
    return Room(width / 2, z0, z0 + length, rng.uniform(2.4, 3.6)), corridor


_WALL_COLORS = np.array([[225, 228, 230], [200, 215, 225], [170, 190, 205], [215, 205, 185], [180, 200, 190],
                         [150, 160, 170], [205, 225, 235], [120, 150, 175]], float)


def _room_wall(b: _SceneBuilder, rng: np.random.Generator, corner: np.ndarray, axis: np.ndarray, width: float,
               height: float, normal: np.ndarray, color: np.ndarray, corridor: bool) -> None:
    """One inner wall: the face, a skirting board, maybe a rail, then doors, windows and frames side by side."""
    up = UP_WORLD
    b.rects(corner, axis * width, up * height, normal, color)
    b.rects(corner, axis * width, up * rng.uniform(0.06, 0.15), normal, _jitter(rng, color * rng.uniform(0.5, 0.8), 8))
    if rng.random() < 0.3:                       # a chair rail
        b.rects(corner + up * rng.uniform(0.8, 1.0), axis * width, up * rng.uniform(0.04, 0.1), normal,
                _jitter(rng, color * 0.7, 8))
    u = rng.uniform(0.2, 1.0)
    while u < width - 0.5:
        kind = rng.choice(3, p=[0.55, 0.15, 0.3] if corridor else [0.25, 0.35, 0.4])
        if kind == 0:                            # a door in its frame
            w, h, y0 = rng.uniform(0.8, 1.0), min(rng.uniform(2.0, 2.2), height - 0.2), 0.0
        elif kind == 1:                          # a window in its frame
            y0 = rng.uniform(0.75, 1.0)
            w, h = rng.uniform(0.8, 2.0), min(rng.uniform(1.0, 1.6), height - y0 - 0.2)
        else:                                    # a picture, a notice board, a cabinet front
            w, h = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
            y0 = rng.uniform(1.0, max(1.01, min(1.9, height - h - 0.2)))
        if u + w > width - 0.2:
            break
        fw = rng.uniform(0.04, 0.1)
        origin = corner + axis * u + up * y0
        below = fw if y0 > 0 else 0.0            # a door's frame stops at the floor
        b.rects(origin - axis * fw - up * below, axis * (w + 2 * fw), up * (h + fw + below), normal,
                _jitter(rng, rng.choice([[235, 235, 235], [60, 60, 65], color * 0.6]), 8))
        fill = ([[60, 80, 110], [40, 60, 90], [150, 170, 185], [90, 70, 50]], [[230, 210, 190], [200, 180, 160]],
                [[40, 40, 40], [70, 110, 150], [180, 140, 90], [150, 150, 200]])[int(kind)]
        b.rects(origin, axis * w, up * h, normal, _jitter(rng, fill[rng.integers(len(fill))], 10))
        u += w + 2 * fw + rng.uniform(0.3, 2.5)


def build_room(rng: np.random.Generator, room: Room, corridor: bool) -> Scene:
    """A closed room seen from inside: floor (tiles, planks or plain), ceiling (panels, lights or plain), four
    walls with their fittings. From inside a convex box every ray meets one face, so the faces need no
    order among themselves; each face's decals follow it, larger before smaller."""
    b = _SceneBuilder()
    hx, z0, z1, height = room.half_x, room.z0, room.z1, room.height
    ex, ez = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    floor_c = _jitter(rng, [[90, 110, 130], [60, 90, 140], [150, 150, 150], [110, 120, 120]][rng.integers(4)], 20)
    b.rects(np.array([-hx, 0, z0]), ex * 2 * hx, ez * (z1 - z0), UP_WORLD, floor_c)
    style = rng.integers(3)
    if style == 0:                               # square tiles, every other one darker
        s = rng.uniform(0.3, 0.8)
        ox, oz = rng.uniform(0, s, 2)
        xs, zs = np.arange(-hx - ox, hx, s), np.arange(z0 - oz, z1, s)
        xx, zz = np.meshgrid(xs, zs)
        alt = ((np.arange(len(zs))[:, None] + np.arange(len(xs))[None]) % 2 == 1)
        x_lo, x_hi = np.clip(xx[alt], -hx, hx), np.clip(xx[alt] + s, -hx, hx)
        z_lo, z_hi = np.clip(zz[alt], z0, z1), np.clip(zz[alt] + s, z0, z1)
        keep = (x_hi - x_lo > 0.02) & (z_hi - z_lo > 0.02)
        org = np.stack([x_lo[keep], np.zeros(keep.sum()), z_lo[keep]], 1)
        b.rects(org, ex * (x_hi - x_lo)[keep, None], ez * (z_hi - z_lo)[keep, None], UP_WORLD,
                floor_c * rng.uniform(0.7, 0.85))
    elif style == 1:                             # planks along the room's length, every other one lighter
        w = rng.uniform(0.12, 0.25)
        xs = np.arange(-hx, hx - w, 2 * w)
        b.rects(np.stack([xs, np.zeros_like(xs), np.full_like(xs, z0)], 1), ex * w, ez * (z1 - z0), UP_WORLD,
                floor_c * rng.uniform(1.1, 1.25))
    ceil_c = _jitter(rng, [235, 238, 240], 12)
    ceiling = np.array([-hx, -height, z0])
    b.rects(ceiling, ex * 2 * hx, ez * (z1 - z0), -UP_WORLD, ceil_c)
    style = rng.integers(3)
    if style == 0:                               # a panel grid: strips across, then strips along
        g, t = rng.uniform(0.6, 1.2), rng.uniform(0.025, 0.05)
        zs, xs = np.arange(z0 + g, z1 - t, g), np.arange(-hx + g, hx - t, g)
        b.rects(np.stack([np.full_like(zs, -hx), np.full_like(zs, -height), zs], 1), ex * 2 * hx, ez * t,
                -UP_WORLD, ceil_c * 0.8)
        # One grey level apart: rasterise fills a run of one colour in one fillPoly call, which leaves
        # the crossings of overlapping polygons open; two colours are two runs, and the second covers them.
        b.rects(np.stack([xs, np.full_like(xs, -height), np.full_like(xs, z0)], 1), ex * t, ez * (z1 - z0),
                -UP_WORLD, ceil_c * 0.8 + 1)
    elif style == 1:                             # light fittings in rows
        lw, ll = rng.uniform(0.3, 0.7), rng.uniform(0.6, 1.4)
        step = ll + rng.uniform(1.0, 3.0)
        zs = np.arange(z0 + 0.5, z1 - ll - 0.3, step)
        cols = [0.0] if hx < 2.5 else [-hx / 2, hx / 2]
        org = np.array([[cx - lw / 2, -height, z] for cx in cols for z in zs]).reshape(-1, 3)
        b.rects(org, ex * lw, ez * ll, -UP_WORLD, _jitter(rng, [250, 252, 255], 3))
    light = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), 0.0, math.sin(a)])
    base = _jitter(rng, _WALL_COLORS[rng.integers(len(_WALL_COLORS))], 12)
    walls = (  # corner (at the floor), horizontal axis, width, inward normal
        (np.array([-hx, 0, z1]), ex, 2 * hx, -ez),
        (np.array([hx, 0, z0]), -ex, 2 * hx, ez),
        (np.array([-hx, 0, z0]), ez, z1 - z0, ex),
        (np.array([hx, 0, z1]), -ez, z1 - z0, -ex),
    )
    for corner, axis, width, normal in walls:
        shade = 0.7 + 0.3 * max(0.0, float(normal @ light))
        _room_wall(b, rng, corner, axis, width, height, normal, base * shade, corridor)
    return b.scene([], ROOM_NEAR)


# --------------------------------------------------------------------------- rasterisation

def clip_near(quads_cam: np.ndarray, near: float = NEAR) -> tuple[np.ndarray, list[np.ndarray]]:
    """Clip convex polygons ``[N, K, 3]`` (camera frame) to ``z ≥ near`` (Sutherland–Hodgman).

    Returns the indices of the polygons that keep any part and, for each, its
    vertices ``[k, 3]`` (k ≤ K + 1), in the original order.
    """
    inside = quads_cam[..., 2] >= near
    keep = np.nonzero(inside.any(axis=1))[0]
    out = [quads_cam[i] for i in keep]
    partial = np.nonzero(~inside[keep].all(axis=1))[0]
    if len(partial):
        p = quads_cam[keep[partial]]
        q = np.roll(p, -1, axis=1)
        pin, qin = inside[keep[partial]], np.roll(inside[keep[partial]], -1, axis=1)
        dz = q[..., 2] - p[..., 2]
        t = np.where(pin != qin, (near - p[..., 2]) / np.where(dz == 0, 1.0, dz), 0.0)
        cross = p + t[..., None] * (q - p)
        cross[..., 2] = near                       # exactly on the plane despite rounding
        cand = np.stack([p, cross], axis=2).reshape(len(p), -1, 3)
        valid = np.stack([pin, pin != qin], axis=2).reshape(len(p), -1)
        for j, k in enumerate(partial):
            out[k] = cand[j][valid[j]]
    return keep, out


def erode_convex(polys: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Move every edge of convex polygons ``[N, K, 2]`` inward by ``d``; also return ``[N]`` ok
    (False where the polygon vanishes: an edge would flip)."""
    p, q = polys, np.roll(polys, -1, axis=1)
    e = q - p
    length = np.linalg.norm(e, axis=-1)
    e = e / np.maximum(length, 1e-12)[..., None]
    area2 = np.sum(p[..., 0] * q[..., 1] - q[..., 0] * p[..., 1], axis=1)
    inward = np.sign(area2)[:, None, None] * np.stack([-e[..., 1], e[..., 0]], axis=-1)
    c = np.sum(inward * p, axis=-1) + d            # edge i: inward·x = c
    n0, c0 = np.roll(inward, 1, axis=1), np.roll(c, 1, axis=1)   # the previous edge
    det = n0[..., 0] * inward[..., 1] - n0[..., 1] * inward[..., 0]
    safe = np.where(np.abs(det) < 1e-12, 1.0, det)
    x = (c0 * inward[..., 1] - c * n0[..., 1]) / safe
    y = (n0[..., 0] * c - inward[..., 0] * c0) / safe
    out = np.stack([x, y], axis=-1)
    e_new = np.roll(out, -1, axis=1) - out
    ok = (np.abs(area2) > 0) & np.all(np.abs(det) >= 1e-12, axis=1) & np.all(np.sum(e_new * e, axis=-1) > 0, axis=1)
    return out, ok


def _erode_reduced(poly: np.ndarray, d: float) -> np.ndarray | None:
    """Erode one convex polygon ``[K, 2]`` whose plain erosion flipped an edge: drop its least
    significant vertex (smallest triangle with its neighbours) until the erosion works; None if it vanishes."""
    while len(poly) >= 3:
        eroded, ok = erode_convex(poly[None], d)
        if ok[0]:
            return eroded[0]
        prev, nxt = np.roll(poly, 1, axis=0), np.roll(poly, -1, axis=0)
        a, b = poly - prev, nxt - poly
        poly = np.delete(poly, np.argmin(np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), axis=0)
    return None


def rasterise(polygons: list[np.ndarray], colors: np.ndarray, width: int, height: int,
              supersample: int = SUPERSAMPLE) -> np.ndarray:
    """Fill pixel-space polygons (``[k, 2]`` each, in order) → premultiplied BGRA coverage ``[H, W, 4]`` uint8.

    Each polygon is filled at ``supersample``× resolution (later ones overwrite
    earlier ones) after an erosion that cancels fillPoly's outward bias, then the
    canvas is area-averaged down: channel 3 is the covered fraction.
    """
    s = supersample
    canvas = np.zeros((height * s, width * s, 4), np.uint8)
    scale = float(1 << FILL_SHIFT)
    by_size: dict[int, list[int]] = {}
    for i, poly in enumerate(polygons):
        by_size.setdefault(len(poly), []).append(i)
    ints: list[np.ndarray | None] = [None] * len(polygons)
    for k, idx in by_size.items():
        hi = np.stack([polygons[i] for i in idx]) * s - 0.5        # continuous → cv2 pixel-centre coordinates
        eroded, ok = erode_convex(hi, ERODE_PX)
        fixed = np.round(eroded * scale).astype(np.int32)
        for j, i in enumerate(idx):
            if ok[j]:
                ints[i] = fixed[j]
            elif (again := _erode_reduced(hi[j], ERODE_PX)) is not None:   # a near-degenerate vertex
                ints[i] = np.round(again * scale).astype(np.int32)
    colors = np.asarray(colors).reshape(-1, 3)
    starts = np.concatenate([[0], np.nonzero(np.any(colors[1:] != colors[:-1], axis=1))[0] + 1, [len(colors)]])
    for start, stop in zip(starts[:-1], starts[1:]):       # one fillPoly per run of equal colour
        run = [p for p in ints[start:stop] if p is not None]
        if run:
            b, g, r = (int(v) for v in colors[start])
            cv2.fillPoly(canvas, run, (b, g, r, 255), cv2.LINE_8, FILL_SHIFT)
    return cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA)


def _area(polys: np.ndarray) -> np.ndarray:
    """Unsigned areas ``[N]`` of polygons ``[N, K, 2]`` (shoelace)."""
    x, y = polys[..., 0], polys[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=-1) - np.roll(x, -1, axis=-1) * y, axis=-1))


def project_scene(camera: SynthCamera, scene: Scene) -> tuple[list[np.ndarray], np.ndarray]:
    """The visible polygons of ``scene`` in pixels (``[k, 2]`` each, painter's order) and their colours ``[M, 3]``."""
    eye = np.asarray(camera.position)
    facing = np.einsum("nk,nk->n", scene.normals, eye[None] - scene.quads[:, 0]) > 0
    idx = np.nonzero(facing)[0]
    cam = camera.to_camera(scene.quads[idx])                       # [N, 4, 3]
    inside = cam[..., 2] >= scene.near
    full = inside.all(axis=1)
    f, c = camera.focal_px, np.array([camera.width / 2, camera.height / 2])
    depth = np.where(inside, cam[..., 2], 1.0)[..., None]
    pix = f * cam[..., :2] / depth + c                             # [N, 4, 2], valid where full
    polys: list[np.ndarray | None] = list(pix)
    lo, hi, area = pix.min(axis=1), pix.max(axis=1), _area(pix)
    part = np.nonzero(inside.any(axis=1) & ~full)[0]
    _, clipped = clip_near(cam[part], scene.near)
    for k, poly in zip(part, clipped):           # the few polygons crossing the near plane
        q = f * poly[:, :2] / poly[:, 2:] + c
        polys[k], lo[k], hi[k], area[k] = q, q.min(axis=0), q.max(axis=0), _area(q[None])[0]
    onscreen = (hi[:, 0] > 0) & (hi[:, 1] > 0) & (lo[:, 0] < camera.width) & (lo[:, 1] < camera.height)
    show = np.nonzero(inside.any(axis=1) & onscreen & (area > MIN_AREA_PX))[0]
    return [polys[i] for i in show], scene.colors[idx[show]]


def background(camera: SynthCamera, rng: np.random.Generator) -> np.ndarray:
    """Sky above the horizon, ground below, anti-aliased along the exact horizon → float32 ``[H, W, 3]``."""
    w, h = camera.width, camera.height
    f = camera.focal_px
    x = ((np.arange(w, dtype=np.float32) + 0.5 - w / 2) / f)[None, :]     # ray = (x, y, 1)
    y = ((np.arange(h, dtype=np.float32) + 0.5 - h / 2) / f)[:, None]
    up = camera.up.astype(np.float32)
    dot = x * up[0] + y * up[1] + up[2]
    sine = dot / np.sqrt(x * x + y * y + 1)                               # elevation of each pixel's ray
    dist = dot * (f / math.hypot(up[0], up[1]))                           # px from the horizon, + on the sky side
    sky_alpha = np.clip(0.5 + dist, 0.0, 1.0)[..., None]
    haze = _jitter(rng, [225, 215, 205], 15).astype(np.float32)
    zenith = _jitter(rng, [200, 140, 80], 30).astype(np.float32)
    soil = _jitter(rng, [95, 110, 115], 15).astype(np.float32)
    sky = haze + (zenith - haze) * np.sqrt(np.clip(sine, 0.0, 1.0))[..., None]
    ground = soil + (haze - soil) * np.exp(-12 * np.clip(-sine, 0, 1))[..., None]
    return sky_alpha * sky + (1 - sky_alpha) * ground


def render(camera: SynthCamera, scene: Scene, rng: np.random.Generator, noise: bool = True) -> np.ndarray:
    """The BGR uint8 image ``[H, W, 3]`` of ``scene`` seen by ``camera``."""
    polys, colors = project_scene(camera, scene)
    cover = rasterise(polys, colors, camera.width, camera.height).astype(np.float32)
    alpha = cover[..., 3:] / 255
    img = background(camera, rng) * (1 - alpha) + cover[..., :3]
    if noise:
        w, h = camera.width, camera.height
        field_ = cv2.resize(rng.normal(0, 1, (6, 6)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
        img *= (1 + rng.uniform(0.02, 0.07) * field_)[..., None]
        img += rng.uniform(1.0, 4.0) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- samples and datasets

@dataclass
class SynthSample:
    camera: SynthCamera
    scene: Scene
    image: np.ndarray        # [H, W, 3] uint8 BGR (before JPEG)


def random_camera(rng: np.random.Generator, width: int, height: int, ranges: SynthRanges,
                  road_half: float, margin: float = 1.0, indoor: bool = False) -> SynthCamera:
    """A camera drawn from ``ranges`` (a range with equal ends is a fixed value), at least ``margin`` m inside
    ``|x| ≤ road_half`` (a road's half-width, or a room's); ``indoor``: its height from ``room_camera_height``."""
    def draw(r: tuple[float, float]) -> float:
        return float(rng.uniform(*r)) if r[1] > r[0] else float(r[0])

    pitch, roll, hfov = draw(ranges.pitch), draw(ranges.roll), draw(ranges.hfov)
    yaw, cam_h = draw(ranges.yaw), draw(ranges.room_camera_height if indoor else ranges.camera_height)
    x = float(rng.uniform(-road_half + margin, road_half - margin))
    return SynthCamera(width, height, pitch, roll, hfov, yaw, (x, -cam_h, 0.0))


SCENES = ("street", "room")


MIN_SIDE = 16            # px: smaller renders hold too few segments to calibrate
MAX_SIDE = 8192          # a render holds ~60 bytes a pixel while drawn: 8192² is ~4 GB (JPEG's own limit: 65500)


def _check_size(width: int, height: int) -> None:
    for name, side in (("width", width), ("height", height)):
        if not (is_integer(side) and MIN_SIDE <= side <= MAX_SIDE):
            raise InvalidOptionError(f"the renders' {name} must be an integer from {MIN_SIDE} to {MAX_SIDE} px, "
                                     f"got {side!r}")


def _check_scene(scene: str) -> None:
    if scene not in SCENES:
        raise InvalidOptionError(f"scene {scene!r} is not one of {', '.join(SCENES)}")


def sample(seed: int, index: int, width: int = 640, height: int = 640, ranges: SynthRanges = SynthRanges(),
           noise: bool = True, scene: str = "street") -> SynthSample:
    """Image ``index`` of the ``scene`` set drawn from ``seed`` (independent of how many are drawn):
    a street, or a room or corridor seen from inside."""
    _check_size(width, height)
    _check_scene(scene)
    rng = np.random.default_rng([seed, index])
    if scene == "street":
        camera = random_camera(rng, width, height, ranges, ROAD_HALF_MIN)   # on the road whatever its width
        built = build_scene(rng, np.asarray(camera.position))
    else:
        room, corridor = random_room(rng)
        camera = random_camera(rng, width, height, ranges, room.half_x, ROOM_MARGIN, indoor=True)
        # The ceiling clears the camera, so that no surface comes nearer than ROOM_MARGIN.
        room = replace(room, height=max(room.height, -camera.position[1] + ROOM_MARGIN))
        built = build_room(rng, room, corridor)
    return SynthSample(camera, built, render(camera, built, rng, noise))


def csv_row(camera: SynthCamera, image_rel: str, lines_rel: str) -> list[str]:
    """The Google Street View CSV row: image, line file, FoV, pitch, roll, focal, hvp1 x, y, hvp2 x, y."""
    hvps = camera.horizontal_vps
    xy = hvps[:, :2] / np.where(np.abs(hvps[:, 2:]) < 1e-300, 1e-300, hvps[:, 2:])
    values = [camera.hfov, camera.pitch, camera.roll, camera.focal_px, *xy[0], *xy[1]]
    return [image_rel, lines_rel] + [repr(float(v)) for v in values]     # repr: the exact doubles round-trip


def write_lines(path: Path, segments: np.ndarray) -> None:
    """A line file as the official tools write it: ``x1,y1,x2,y2`` per row."""
    text = io.StringIO()
    np.savetxt(text, np.asarray(segments, np.float64).reshape(-1, 4), fmt="%.6f", delimiter=",")
    replace_file(path, text.getvalue().encode())


def write_dataset(out: str | Path, n: int, seed: int = 0, width: int = 640, height: int = 640,
                  ranges: SynthRanges = SynthRanges(), lines: str = "auto", progress=None,
                  scene: str = "street") -> dict:
    """Write ``n`` images in the Google Street View layout under ``out``; return the run's statistics.

    ``out/images/synth_NNNNNN.jpg``, ``out/lines/synth_NNNNNN_line.csv`` (LSD on the
    decoded JPEG, as the datasets ship them), ``out/synthetic.csv`` (no header, GSV
    columns, paths relative to ``out``) and ``out/synthetic.json`` (generator settings
    and, per image, ``sample_index`` — ``sample(seed, sample_index, W, H, ranges, scene=scene)``
    rebuilds it — yaw and camera position). ``scene``: ``"street"`` or ``"room"`` (rooms and corridors
    seen from inside). ``progress``: called with each image name.
    """
    from runtime.pipeline.lines import detect_segments

    for name, value in (("n", n), ("seed", seed)):      # before anything in ``out`` is touched
        if not (is_integer(value) and value >= 0):
            raise InvalidOptionError(f"{name} must be an integer >= 0, got {value!r}")
    if not isinstance(ranges, SynthRanges):
        raise InvalidOptionError(f"ranges must be a SynthRanges, got {type(ranges).__name__}")
    _check_size(width, height)
    _check_scene(scene)
    _check_view(ranges, width, height)
    if not str(out).strip():
        raise InvalidOptionError("the output folder's name is empty; give one (it would be the current folder).")
    root = Path(out)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "lines").mkdir(exist_ok=True)
    # A run into an earlier one's folder: its ground truth goes first, so that an interrupted run leaves
    # images without a CSV (eval refuses it) rather than new images under the old run's truth; its files
    # beyond this run's n go at the end (ours only: synth_NNNNNN names).
    for name in (CSV_NAME, META_NAME):
        (root / name).unlink(missing_ok=True)
    rows, extras, bare = [], [], 0
    start = time.perf_counter()
    render_s = 0.0
    for i in range(n):
        t0 = time.perf_counter()
        for attempt in range(20):        # a camera facing a blank wall can leave too few segments
            index = i + attempt * RETRY_STRIDE
            s = sample(seed, index, width, height, ranges, scene=scene)
            ok, buf = cv2.imencode(".jpg", s.image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if not ok:
                raise OSError("OpenCV could not encode a JPEG; check the opencv-python-headless install.")
            decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            segs, backend = detect_segments(decoded, lines, return_backend=True)
            if len(segs) >= MIN_SEGMENTS:
                break
        else:
            bare += 1                    # 20 cameras all facing bare walls: the last is kept, and counted
        render_s += time.perf_counter() - t0
        name = f"synth_{i:06d}"
        image_rel, lines_rel = f"images/{name}.jpg", f"lines/{name}_line.csv"
        replace_file(root / image_rel, buf.tobytes())
        write_lines(root / lines_rel, segs)
        rows.append(",".join(csv_row(s.camera, image_rel, lines_rel)))
        extras.append({"image": image_rel, "sample_index": index, "yaw": s.camera.yaw,
                       "position": list(s.camera.position),
                       "hfov": s.camera.hfov, "vfov": s.camera.vfov, "segments": int(len(segs)), "retries": attempt})
        if progress is not None:
            progress(name)
    for folder, pattern in (("images", r"synth_(\d{6,})\.jpg"), ("lines", r"synth_(\d{6,})_line\.csv")):
        for old in (root / folder).iterdir():
            if (found := re.fullmatch(pattern, old.name)) and int(found.group(1)) >= n and not (
                    old.is_dir() and not old.is_symlink()):           # ours are files; a folder is left alone
                old.unlink()
    elapsed = time.perf_counter() - start
    meta = {"n": n, "seed": seed, "size": [width, height], "scene": scene, "ranges": asdict(ranges),
            "lines_backend": backend if n else None, "few_segments": bare, "images": extras}
    replace_file(root / META_NAME, json.dumps(meta, indent=1).encode())
    replace_file(root / CSV_NAME, ("\n".join(rows) + ("\n" if rows else "")).encode())   # last: the run is complete
    return {"n": n, "seconds": elapsed, "images_per_s": n / elapsed if elapsed > 0 else float("inf"),
            "render_and_lsd_s": render_s, "csv": str(root / CSV_NAME), "few_segments": bare}


MAX_VFOV_DEG = 170.0       # beyond it the renders' near geometry no longer fills the view (holes of background)


def _check_view(ranges: SynthRanges, width: int, height: int) -> None:
    """Refuse ranges whose widest horizontal FoV gives a vertical one over ``MAX_VFOV_DEG`` at this size (a
    16x2048 room at 100° left half of each image uncovered)."""
    top = ranges.hfov[1]
    vfov = math.degrees(2 * math.atan(math.tan(math.radians(top) / 2) * height / width))
    if vfov > MAX_VFOV_DEG:
        raise InvalidOptionError(f"a horizontal FoV of {top:g}° on {width}x{height} images is a vertical FoV of "
                                 f"{vfov:.1f}°, more than the renders cover ({MAX_VFOV_DEG:g}°); narrow --hfov or "
                                 "give the images a wider aspect.")
