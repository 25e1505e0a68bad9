"""The official per-image errors and their aggregation (SOFI ``util/test*.py``, ``results.py``).

Ground truth (reference/sofi.md §3.1; CSV pitch ``p`` and roll ``r`` in degrees):
``up = (−sin r·cos p, −cos r·cos p, sin p)``, normalised focal ``f_n = ρ·focal_px``
(``ρ = 2/min(W, H)``; Holicity: ``f_n = 1/tan(fov/2)``), horizon ``(up_x, up_y, f_n·up_z)``
in the normalised frame, ``fovy = 2·atan(H/(2·focal_px))``. HLW gives the horizon
as two points in centred pixels with y up.

Errors (§3.3): up direction ``deg(acos(clip(|cos|, 0, 1)))``; pitch and roll from
``pitch = asin(up_z)``, ``roll = atan(−up_x/up_y)`` of both vectors (the prediction
negated when ``cos < 0``), absolute differences in degrees; FoV ``|Δ fovy|`` in
degrees; horizon ``max(|Δy_left|, |Δy_right|)/H`` with the two lines evaluated at the
left and right image borders. Horizon AUC (§3.4): the official ``AA()`` (``auc``), and for the
horizon benchmarks ECD and YUD the trapezoid rule of Lezama's ``calc_auc.m`` (``auc_trapezoid``,
reference/horizon-benchmarks.md), which the published ECD/YUD tables use.

The horizon is evaluated at the borders x = ±W/2 (centred pixels). For W ≤ H that is
exactly the official GSV/Holicity ``compute_hl_np`` (which evaluates at x_n = ±1 and
scales by W/2), and for every shape it is the official HLW ``compute_horizon`` /
``compute_horizon_hlw``; for landscape images in the GSV layout the official GSV code
would mix units (x_n = ±1 is not the border there) and this module does not.
"""
from __future__ import annotations

import math

import numpy as np

from runtime.geometry import fov_from_focal

THRESHOLDS: tuple[float, ...] = (0.10, 0.15, 0.25)
ERROR_COLUMNS: tuple[str, ...] = ("angle-err", "pitch-err", "roll-err", "fovy-err", "hl-err")
_EPS_B = 1e-6            # the official clamp of the horizon's b coefficient
_EPS_ZVP = 1e-7


# --------------------------------------------------------------------------- ground truth

def gt_up_vector(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Official ground-truth up ``[3]``: column 1 of ``Rz(roll)·Rx(pitch)`` with row 1 negated."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    return np.array([-math.sin(r) * math.cos(p), -math.cos(r) * math.cos(p), math.sin(p)])


def normalised_focal(focal_px: float, width: int, height: int) -> float:
    """``ρ·focal_px`` with ``ρ = 2/min(W, H)``."""
    return 2.0 * focal_px / min(width, height)


def gt_horizon(up: np.ndarray, f_n: float) -> np.ndarray:
    """Normalised horizon line ``(up_x, up_y, f_n·up_z)`` ``[3]``."""
    return np.array([up[0], up[1], f_n * up[2]], dtype=np.float64)


def gt_zvp(up: np.ndarray, f_n: float) -> np.ndarray:
    """Normalised zenith VP ``(f_n·up_x/up_z, f_n·up_y/up_z, 1)`` ``[3]`` (up flipped so up_z ≥ 0)."""
    z = np.asarray(up, np.float64).copy()
    if z[2] < 0:
        z = -z
    z = f_n * z / max(z[2], _EPS_ZVP)
    z[2] = 1.0
    return z


def gt_fovy(focal_px: float, height: int) -> float:
    """Vertical FoV (radians) of the full image height."""
    return fov_from_focal(focal_px, height)


# --------------------------------------------------------------------------- per-image errors

def decompose_up_vector(v: np.ndarray) -> tuple[float, float]:
    """Official ``(asin(v_z), atan(−v_x/v_y))`` in radians (+CSV pitch, −CSV roll for the GT vector)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        roll = float(np.arctan(-v[0] / v[1]))
    return float(np.arcsin(np.clip(v[2], -1.0, 1.0))), roll


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / max(float(np.linalg.norm(v)), _EPS_ZVP)


def up_vector_errors(up_pred: np.ndarray, up_gt: np.ndarray) -> tuple[float, float, float]:
    """Up-direction, pitch and roll errors in degrees (official ``compute_up_vector_error``)."""
    pred, gt = _unit(up_pred), _unit(up_gt)
    cos = float(np.dot(pred, gt))
    gt_pitch, gt_roll = decompose_up_vector(gt)
    pred_pitch, pred_roll = decompose_up_vector(-pred if cos < 0 else pred)
    angle = math.degrees(math.acos(min(max(abs(cos), 0.0), 1.0)))
    return angle, math.degrees(abs(pred_pitch - gt_pitch)), math.degrees(abs(pred_roll - gt_roll))


def fovy_error(pred_deg: float, gt_deg: float) -> float:
    """``|pred − gt|`` in degrees."""
    return abs(float(pred_deg) - float(gt_deg))


def horizon_y_normalised(hl: np.ndarray, width: int, height: int) -> np.ndarray:
    """``[2]`` y (centred px, y down) of a normalised horizon at the left and right borders x = ∓W/2."""
    a, b, c = (float(v) for v in hl)
    if b < 0:
        a, b, c = -a, -b, -c
    b = max(b, _EPS_B)
    s = min(width, height) / 2
    x = np.array([-width / 2, width / 2]) / s
    return (-a * x - c) / b * s


def horizon_y_pixels(line: np.ndarray, width: int, height: int) -> np.ndarray:
    """Same as ``horizon_y_normalised`` for a pixel line ``a·x + b·y + c = 0`` (image spans [0, W] × [0, H]),
    scaled first to a unit normal ``(a, b)``: the line, not how it is written, sets the result (the clamp of
    ``b`` is on a unit normal's)."""
    a, b, c = (float(v) for v in line)
    norm = math.hypot(a, b)
    if not (math.isfinite(norm) and norm > 0 and math.isfinite(c)):
        raise ValueError(f"the horizon ({a:g}, {b:g}, {c:g}) is not a line a·x + b·y + c = 0.")
    a, b, c = a / norm, b / norm, c / norm
    s = min(width, height) / 2
    return horizon_y_normalised(np.array([a, b, (c + a * width / 2 + b * height / 2) / s]), width, height)


def horizon_y_hlw(x1: float, y1: float, x2: float, y2: float, width: int) -> np.ndarray:
    """``[2]`` y (centred px, y down) at x = ∓W/2 of an HLW annotation (centred px, y up): official GT."""
    a, b, c = np.cross([x2, -y2, 1.0], [x1, -y1, 1.0])
    if b < 0:
        a, b, c = -a, -b, -c
    b = max(b, _EPS_B)
    half = width / 2
    return np.array([(half * a - c) / b, (-half * a - c) / b])


def horizon_error(y_pred: np.ndarray, y_gt: np.ndarray, height: int) -> float:
    """``max(|Δy_left|, |Δy_right|)/H``."""
    return float(np.max(np.abs(np.asarray(y_pred, float) - np.asarray(y_gt, float)))) / height


# --------------------------------------------------------------------------- aggregation

def auc(errors: np.ndarray, threshold: float) -> float:
    """The official ``AA()``: area (in %) under the empirical CDF of ``errors`` on [0, threshold], over threshold."""
    x = np.sort(np.asarray(errors, np.float64))
    if x.size == 0:
        return float("nan")
    y = (1 + np.arange(len(x))) / len(x)
    index = np.searchsorted(x, threshold)
    x = np.concatenate([x[:index], [threshold]])
    y = np.concatenate([y[:index], [threshold]])        # the appended y is never used (as in AA)
    return float(((x[1:] - x[:-1]) * y[:-1]).sum() / threshold * 100)


def auc_trapezoid(errors: np.ndarray, threshold: float) -> float:
    """Lezama's ``calc_auc.m`` (the ECD/YUD tables): errors clipped at ``threshold`` and sorted, the
    polyline through ``(e_k, k/n)`` and ``(threshold, 1)`` integrated by the trapezoid rule, over
    threshold, in %. NaN counts as a miss, like an error beyond the threshold."""
    e = np.asarray(errors, np.float64).ravel()
    if e.size == 0:
        return float("nan")
    x = np.concatenate([np.sort(np.where(np.isnan(e), threshold, np.minimum(e, threshold))), [threshold]])
    y = np.concatenate([np.arange(1, e.size + 1) / e.size, [1.0]])
    return float(((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2).sum() / threshold * 100)


AUC_RULES = {"step": auc, "trapezoid": auc_trapezoid}     # --auc: the official AA(), Lezama's calc_auc.m


def statistics(values: np.ndarray) -> dict[str, float]:
    """Mean, sample std (pandas' ``ddof=1``), median and max of ``values`` (NaN-free)."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan"), "max": float("nan")}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else float("nan"),
            "median": float(np.median(v)), "max": float(v.max())}
