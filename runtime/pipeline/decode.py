"""Step 6 — network outputs → camera, per the output semantics the model declares.

All three architectures predict in the normalised frame of ``queries.py`` (origin
at the image centre, y down, unit ``s = min(W, H)/2`` px):

* ``pred_zvp``: the zenith vanishing point, homogeneous (SOFI raw, CTRL-C/MSCC unit
  norm; scale and sign are free either way).
* ``pred_fovy``: a vertical field of view in radians (SOFI: the raw head output;
  CTRL-C/MSCC: ``sigmoid·π`` is already inside the network).
* ``pred_hl``: the horizon, a homogeneous line in the same frame (scale-free).

Which height the FoV spans follows the official ground truth
``fovy = 2·atan(h/(2·focal_px))`` of the image the network saw:

* ``crop`` protocol: the network sees the central square of side ``min(W, H)``, so
  ``focal_px = (min(W, H)/2) / tan(fovy/2)``;
* ``resize`` protocol: the network sees the whole (stretched) image, whose height
  is H, so ``focal_px = (H/2) / tan(fovy/2)``.

The two agree for square and landscape images (H = min); for portrait images under
``resize`` the official code's ``f_n = 1/tan(fovy/2)`` silently assumes H = min(W, H),
and this module follows the ground-truth definition instead. Then ``f_n = focal_px/s``
and the up vector is ``up ∝ (z₁, z₂, f_n·z₃)`` (the official ``(z₁/z₃, z₂/z₃, f_n)``
without the division, so a vanishing point at infinity works), signed so that
``up_y < 0`` (an upright camera: the official code leaves the sign to the ground truth).
A predicted ``fovy`` outside (0, π) (SOFI's raw head can give one) is clipped to
[1e-4, π − 1e-4] rad; ``Calibration.raw`` keeps the value as predicted.
"""
from __future__ import annotations

import math

import numpy as np

from runtime.archs import (FOVY, HL, OUTPUT_SEMANTICS, SCORE_CLASS_LINES, SEMANTICS_CHOICES,
                           VERTICAL_HORIZONTAL_LINES, ZVP, aux_name, line_logits_kind)
from runtime.errors import InvalidOptionError, ModelOutputError, OutputValueError, UnknownArchError
from runtime.geometry import focal_from_fov, fov_from_focal, intrinsics, pixel_points
from runtime.pipeline.calibration import Calibration
from runtime.pipeline.image import DEFAULT_IMAGE_PROTOCOL, PROTOCOLS
from runtime.pipeline.limits import is_integer

MAX_IMAGE_SIDE = 2**31 - 1           # px: OpenCV's int32 dimensions; a size is a count, not an array or NaN

_SOFI_LINES = line_logits_kind(SCORE_CLASS_LINES)
_CTRLC_LINES = line_logits_kind(VERTICAL_HORIZONTAL_LINES)
_FOVY_MIN = 1e-4                                 # rad; keeps tan(fovy/2) finite and positive


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))      # no overflow for large |x|, unlike 1/(1+exp(-x))


def _pick(outputs: dict, key: str, index: int, tail: tuple[int, ...]) -> np.ndarray:
    """``outputs[key]`` for batch item ``index`` as float64 of shape ``tail`` (batched ``[B, *tail]`` or not)."""
    if key not in outputs:
        raise ModelOutputError(f"network outputs lack {key!r} (have {sorted(outputs)}); re-export the model.")
    arr = np.asarray(outputs[key], dtype=np.float64)
    if arr.ndim == len(tail) + 1:
        if not -len(arr) <= index < len(arr):
            raise InvalidOptionError(f"index {index} is outside the batch of {len(arr)} in {key!r}.")
        arr = arr[index]
    return arr.reshape(tail)


def fov_reference_height(width: int, height: int, protocol: str = DEFAULT_IMAGE_PROTOCOL) -> float:
    """Pixel height spanned by the predicted ``fovy``: ``min(W, H)`` for ``crop``, ``H`` for ``resize``."""
    if protocol not in PROTOCOLS:
        raise InvalidOptionError(f"unknown image protocol {protocol!r}; choose one of {PROTOCOLS}.")
    return float(min(width, height) if protocol == "crop" else height)


def _check_values(zvp: np.ndarray, fovy: float, hl: np.ndarray, suffix: str) -> None:
    """Raise OutputValueError unless the heads hold a camera: finite numbers, a zenith VP and a horizon
    normal that are not zero (a NaN would reach every field of the result, and JSON has no NaN)."""
    finite = np.isfinite(zvp).all() and math.isfinite(fovy) and np.isfinite(hl).all()
    if not finite or not np.any(zvp) or not np.any(hl[:2]):
        raise OutputValueError(
            f"the model's outputs for this input are no camera ({ZVP.name + suffix} {zvp.tolist()}, "
            f"{FOVY.name + suffix} {fovy}, {HL.name + suffix} {hl.tolist()}); the input is skipped. If every "
            "input gives this, the model file is broken.")


def up_from_zvp(zvp: np.ndarray, f_n: float) -> np.ndarray:
    """Unit up vector ``[3]`` (camera frame) from a normalised homogeneous zenith VP and normalised focal."""
    up = np.array([zvp[0], zvp[1], f_n * zvp[2]], dtype=np.float64)
    top = float(np.abs(up).max())
    if top > 1e150 or 0 < top < 1e-150:               # a homogeneous point's scale is free, but its norm would
        up = up / top                                  # overflow to inf (up 0, NaN zenith) or underflow to 0
    sign = -np.sign(up[1]) if up[1] != 0 else (1.0 if up[2] >= 0 else -1.0)
    return sign * up / max(np.linalg.norm(up), 1e-300)


def horizon_to_pixels(hl: np.ndarray, width: int, height: int) -> np.ndarray:
    """Normalised line ``[3]`` → pixel line ``a·x + b·y + c = 0`` with ``a² + b² = 1``, ``b ≥ 0``."""
    s = min(width, height) / 2
    a, b, c = (float(v) for v in hl)
    line = np.array([a, b, c * s - a * width / 2 - b * height / 2])
    norm = math.hypot(a, b)
    if norm > 0:
        line /= norm
    return -line if (line[1] < 0 or (line[1] == 0 and line[0] < 0)) else line


def horizon_border_points(line: np.ndarray, width: int, height: int) -> np.ndarray:
    """``[2, 2]`` points of a pixel line on x = 0 and x = W (on y = 0 and y = H if nearly vertical)."""
    a, b, c = (float(v) for v in line)
    if abs(b) >= 1e-9 * abs(a) and b != 0:
        return np.array([[0.0, -c / b], [float(width), -(c + a * width) / b]])
    if a == 0:
        return np.full((2, 2), np.nan)
    return np.array([[-c / a, 0.0], [-(c + b * height) / a, float(height)]])


def classify_lines(outputs: dict, kind: str, count: int, index: int = 0, suffix: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Class ``[count]`` int8 (0 other, 1 vertical, 2 horizontal) and score ``[count]`` of the first slots.

    SOFI: per-class sigmoids of ``pred_line_class_logits`` (0 neither, 1 vertical,
    2 horizontal), the class is their argmax; the score is the sigmoid of
    ``pred_line_score_logits``. CTRL-C/MSCC: sigmoids p_v, p_h of the two binary
    heads; vertical if p_v ≥ 0.5 and p_v ≥ p_h, horizontal if p_h ≥ 0.5 and p_h > p_v,
    else other; the score is max(p_v, p_h).
    """
    if count == 0:
        return np.zeros(0, np.int8), np.zeros(0, np.float32)
    if kind == _SOFI_LINES:
        score_head, class_head = (t.name + suffix for t in SCORE_CLASS_LINES)
        probs = _sigmoid(_pick(outputs, class_head, index, (-1, 3))[:count])
        score = _sigmoid(_pick(outputs, score_head, index, (-1, 1))[:count, 0])
        cls = np.argmax(probs, axis=1)
    elif kind == _CTRLC_LINES:
        v_head, h_head = (t.name + suffix for t in VERTICAL_HORIZONTAL_LINES)
        pv = _sigmoid(_pick(outputs, v_head, index, (-1, 1))[:count, 0])
        ph = _sigmoid(_pick(outputs, h_head, index, (-1, 1))[:count, 0])
        score = np.maximum(pv, ph)
        cls = np.where(score < 0.5, 0, np.where(pv >= ph, 1, 2))
    else:
        raise ModelOutputError(f"unknown line-logit semantics {kind!r}; expected {_SOFI_LINES!r} or "
                               f"{_CTRLC_LINES!r}; re-export the model.")
    if np.isnan(score).any() or (kind == _SOFI_LINES and np.isnan(probs).any()):
        # NaN compares false: every line read as one class, and --json printed NaN scores.
        raise OutputValueError(f"the model's line logits{suffix and ' (' + suffix[1:] + ')'} for this input hold NaN; "
                               "the input is skipped. If every input gives this, the model file is broken.")
    return cls.astype(np.int8), score.astype(np.float32)


def decode_outputs(arch: str, outputs: dict, width: int, height: int, *, protocol: str = DEFAULT_IMAGE_PROTOCOL,
                   segments: np.ndarray | None = None, index: int = 0, layer: int | None = None,
                   semantics: dict[str, str] | None = None, model_file: str | None = None,
                   lines_backend: str | None = None) -> Calibration:
    """Raw outputs (``{name: array}``, batched or not) of a ``W×H`` image → ``Calibration``.

    ``segments`` ``[K, 4]`` px are the segments in the first K line slots (they get a
    class and a score); ``layer=i`` decodes the auxiliary outputs ``KEY_aux{i}``;
    ``semantics`` overrides ``OUTPUT_SEMANTICS[arch]`` (the model's metadata).
    """
    for name, size in (("width", width), ("height", height)):
        if not (is_integer(size) and 1 <= size <= MAX_IMAGE_SIDE):
            raise InvalidOptionError(f"{name} must be the image's size in pixels, an integer from 1 to "
                                     f"{MAX_IMAGE_SIDE}, got {size!r}.")
    if arch not in OUTPUT_SEMANTICS and semantics is None:
        raise UnknownArchError(f"unknown arch {arch!r}; expected one of {tuple(OUTPUT_SEMANTICS)}.")
    sem = {**OUTPUT_SEMANTICS.get(arch, {}), **(semantics or {})}
    for key in ("zvp", "hl", "fovy"):
        allowed = SEMANTICS_CHOICES[key]
        if sem.get(key) not in allowed:
            raise ModelOutputError(f"{arch}: unsupported {key} semantics {sem.get(key)!r}; expected one of "
                                   f"{allowed}; re-export the model.")
    suffix = "" if layer is None else aux_name("", layer)

    zvp = _pick(outputs, ZVP.name + suffix, index, (3,))
    fovy = float(_pick(outputs, FOVY.name + suffix, index, (1,))[0])
    hl = _pick(outputs, HL.name + suffix, index, (3,))
    _check_values(zvp, fovy, hl, suffix)

    fovy = min(max(fovy, _FOVY_MIN), math.pi - _FOVY_MIN)
    focal = focal_from_fov(fovy, fov_reference_height(width, height, protocol))
    up = up_from_zvp(zvp, focal / (min(width, height) / 2))
    K = intrinsics(focal, width, height)
    vp = pixel_points(K @ up)
    horizon = horizon_to_pixels(hl, width, height)

    segs = np.zeros((0, 4), np.float32) if segments is None else np.asarray(segments, np.float32).reshape(-1, 4)
    cls, score = classify_lines(outputs, sem.get("line_logits", ""), len(segs), index, suffix)
    batched = np.ndim(outputs[ZVP.name + suffix]) == 2
    raw = {k: np.asarray(v)[index] if batched else np.asarray(v) for k, v in outputs.items()}
    return Calibration(
        image_size=(int(width), int(height)), up=up,
        pitch=math.degrees(math.asin(float(np.clip(up[2], -1.0, 1.0)))),
        roll=math.degrees(math.atan2(up[0], -up[1])),
        vfov=math.degrees(fov_from_focal(focal, height)),
        hfov=math.degrees(fov_from_focal(focal, width)),
        focal_px=focal, K=K, zenith_vp=vp, horizon=horizon,
        horizon_points=horizon_border_points(horizon, width, height),
        segments=segs, line_class=cls, line_score=score,
        arch=arch, model_file=model_file, protocol=protocol, lines_backend=lines_backend, raw=raw)
