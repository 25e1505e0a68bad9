"""A weight-free calibrator: LSD segments → Manhattan vanishing points → the camera.

>>> cal = ClassicalCalibrator().calibrate("photo.jpg")
>>> cal.pitch, cal.roll, cal.vfov, cal.reliable, cal.confidence

The same interface and result as ``runtime.Calibrator`` (``calibrate``,
``calibrate_batch``, a ``Calibration``), with no model file: the vanishing points
come from ``runtime.classical.vanishing.fit_manhattan``, the horizon (and with it the
pitch and the focal) from the zenith and every horizontal VP found
(``runtime.classical.horizon.fit_horizon``), and the camera is built by
``decode_outputs`` from the equivalent "network outputs" (zenith VP, FoV across the
short side, horizon), so every sign convention is the one of ``calibration.py``.

Reliability. The up direction is *reliable* when the zenith vanishing point is
supported beyond chance, or both horizontal ones are and they fix the focal. The
focal comes from the vanishing points when two finite orthogonal ones fix it, or a
finite zenith and the horizon of the horizontal VPs (f² = −d_z·h)
(``focal_source="vanishing points"``), else it is the prior FoV
(``focal_source="default"``, e.g. a level camera whose vertical VP is at infinity
and a single horizontal VP) — unless the caller gives it (``focal_px=``, ``focal_source="given"``; with
``focal_sigma=`` it is a prior instead, combined with the vanishing points', ``focal_source="prior"``; without
``focal_px``, a photo file's EXIF focal is such a prior, ``focal_source="exif"``;
``principal_point=`` likewise replaces the image centre). Without a reliable up direction the result is the
*prior camera* — level (pitch = roll = 0; tilted, by at most 30°, just enough to
be orthogonal to a lone significant horizontal VP, which fixes the pitch of a
camera looking down a road) with the default FoV — flagged ``reliable=False``, ``confidence=0``,
``status`` "no reliable vanishing points: …"; with ``on_unreliable="raise"`` a
``NoVanishingPointsError`` is raised instead (what the CLI wants: it reports the
image and goes on).

Ensemble. The RANSAC of ``fit_manhattan`` is seeded, and on real photos its seed moves the horizon:
near-equal local optima of the Manhattan frame (a focal 3 % off, a roll 0.1° off) carry different
horizontal-VP votes. ``ensemble=N`` fits the frame with the seeds ``seed … seed + N − 1`` and returns the
member whose horizon is nearest the members' median (the medoid, so that the camera, VPs and quality
fields stay those of one consistent fit). On Eurasian Cities one seed scores AUC 90.7 ± 0.4 (seeds 0–9),
three 90.8 ± 0.5, at N times the cost beyond LSD (docs/classical.md).

``confidence`` in [0, 1] is a heuristic: ``e(S)·exp(−σ_h/0.02)·(1 − rival)·(1 or 0.6)`` with
``e(S) = min(S, 20)/20`` the evidence (S = −log10 NFA of the zenith VP, or of the weaker
horizontal VP when the up direction comes from those), σ_h the horizon's 1-σ as a fraction of the
image height and ``rival`` the support of the best disagreeing horizon over the winner's (both from
``horizon.py``), and 0.6 when the focal is the default. On Eurasian Cities the least confident 20 %
hold all the errors above 0.1 of the height (docs/classical.md).
"""
from __future__ import annotations

import math
import os
from collections.abc import Mapping, Set as AbstractSet
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.geometry import focal_from_fov, fov_from_focal, intrinsics, pixel_points
from runtime.pipeline.calibration import Calibration, per_image
from runtime.pipeline.decode import decode_outputs, horizon_border_points
from runtime.errors import InvalidOptionError, NoVanishingPointsError, SofiEdgeError
from runtime.pipeline.exif import ExifError, ExifFocal, exif_reading
from runtime.pipeline.image import load_bgr, out_of_memory_is_this_inputs
from runtime.pipeline.limits import finite_float
from runtime.pipeline.lines import check_segments, detect_segments, resolve_backend
from runtime.classical.horizon import KNOWN_FOCAL_SIGMA, KNOWN_PP_SIGMA, HorizonParams, fit_horizon
from runtime.classical.vanishing import MIN_FIT_SEGMENTS, ManhattanFit, VPParams, fit_manhattan, vps_of

ARCH = "classical"
PROTOCOL = "none"                  # no network input: the whole image (principal point at its centre unless given)
UNRELIABLE = "no reliable vanishing points"
ON_UNRELIABLE = ("flag", "raise")
_SEMANTICS = {"zvp": "unit_homogeneous", "hl": "unit_homogeneous", "fovy": "radians"}
_EVIDENCE_FULL = 20.0              # −log10 NFA at which the evidence term saturates
_HORIZON_SIGMA_SCALE = 0.02       # σ of the horizon (fraction of the image height) at which confidence is 1/e
_DEFAULT_FOCAL_FACTOR = 0.6
_PRIOR_TILT_MAX_DEG = 30.0         # a lone horizontal VP tilts the flagged prior camera at most this much
MAX_ENSEMBLE = 32                  # seeded fits per image at most (each costs one classical run)
FOCAL_SIGMA_RANGE = (KNOWN_FOCAL_SIGMA, 1.0)   # a focal prior's σ of log f: tighter is a held focal (give no
                                                 # focal_sigma), wider says nothing
KNOWN_FOCAL_RANGE = (0.01, 1000.0)  # a given focal / half the short side: FoV 178.9° to 0.11° across it
EXIF_FOCAL_SIGMA = 0.1             # σ of log f of a focal from EXIF (a prior: crops, digital zoom, rounding)
NOT_READ = object()                # calibrate()'s exif= default: read a path's own, none for an array


@dataclass
class ClassicalCalibration(Calibration):
    """A ``Calibration`` with the classical calibrator's quality fields (also in ``to_dict()['quality']``)."""

    reliable: bool = False
    confidence: float = 0.0
    status: str = ""
    focal_source: str = "default"                  # "vanishing points", "default", "given" (focal_px=),
                                                   # "prior" (focal_px= with focal_sigma=) or "exif"
    exif: str = ""                                 # what the file's EXIF said of the focal ("": not read)
    vanishing_points: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))   # [3, 3] px, row 0 zenith
    vp_inliers: np.ndarray = field(default_factory=lambda: np.zeros(3, np.int64))          # [3] segments per VP
    vp_log10_nfa: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))           # [3] see vanishing.py
    up_sigma_deg: float = math.inf
    horizon_sigma: float = math.inf                # 1-σ of the horizon, fraction of the image height
    horizon_rival: float = 1.0                     # support of the best disagreeing horizon / the winner's
    horizontal_vps: int = 0                        # significant horizontal VPs found (any directions)

    def to_dict(self, include_lines: bool = False) -> dict:
        """``Calibration.to_dict`` plus ``"quality"`` (inf and NaN as null: JSON has neither)."""
        d = super().to_dict(include_lines)
        d["quality"] = {
            "reliable": bool(self.reliable), "confidence": float(self.confidence), "status": self.status,
            "focal_source": self.focal_source, "exif": self.exif,
            "vanishing_points": [_finite(row) for row in np.asarray(self.vanishing_points, float)],
            "vp_inliers": [int(v) for v in self.vp_inliers], "vp_log10_nfa": _finite(self.vp_log10_nfa),
            "up_sigma_deg": _finite([self.up_sigma_deg])[0],
            "horizon_sigma": _finite([self.horizon_sigma])[0], "horizon_rival": float(self.horizon_rival),
            "horizontal_vps": int(self.horizontal_vps),
        }
        return d


def _finite(values) -> list[float | None]:
    """Floats of ``values`` (any shape, flattened) with inf/NaN as None."""
    return [float(v) if np.isfinite(v) else None for v in np.ravel(np.asarray(values, float))]


def long_segments(segments: np.ndarray) -> np.ndarray:
    """Given segments ``[N, ≥4]`` longer than ``MIN_LINE_LENGTH`` (as ``filter_segments``), kept in float64."""
    raw = check_segments(segments)                      # every row: the same checks and messages
    return raw[np.hypot(raw[:, 2] - raw[:, 0], raw[:, 3] - raw[:, 1]) > C.MIN_LINE_LENGTH, :4]


def _pixel_vps(directions: np.ndarray, focal_px: float, width: int, height: int) -> np.ndarray:
    """Camera-frame directions ``[3, 3]`` → pixel VPs ``[3, 3]``: ``(x, y, 1)``, or ``(dx, dy, 0)`` at infinity."""
    return pixel_points(directions @ intrinsics(focal_px, width, height).T)


def _turn_frame(frame: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``frame`` ``[3, 3]`` (rows, zenith first) turned by the smallest rotation that takes its zenith to ``up``."""
    a, b = frame[0], up / np.linalg.norm(up)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-15 or c < -0.5:         # same direction (or, never here, far apart)
        return frame.copy()
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    R = np.eye(3) + vx + vx @ vx / (1 + c)
    return frame @ R.T


def _camera(up: np.ndarray, focal_n: float, width: int, height: int) -> Calibration:
    """The ``Calibration`` of an up vector and normalised focal, through ``decode_outputs``."""
    outputs = {"pred_zvp": np.array([up[0], up[1], up[2] / focal_n]),
               "pred_fovy": np.array([fov_from_focal(focal_n, 2)]),     # across min(W, H): the "crop" reference
               "pred_hl": np.array([up[0], up[1], focal_n * up[2]])}
    return decode_outputs(ARCH, outputs, width, height, protocol="crop", semantics=_SEMANTICS)


def _prior_up(fit: ManhattanFit | None, focal_n: float | None = None) -> np.ndarray:
    """The flagged result's up ``[3]``: level ``(0, −1, 0)``, or with one significant horizontal VP (and
    no zenith VP) the up orthogonal to it nearest to level, when that is within ``_PRIOR_TILT_MAX_DEG``
    of level — e.g. the road's VP of a camera looking down a street fixes the pitch, not the roll."""
    level = np.array([0.0, -1.0, 0.0])
    if fit is None or fit.significant[0] or fit.significant[1:].sum() != 1:
        return level
    d = fit.directions[1 + int(np.argmax(fit.significant[1:]))]
    if focal_n is not None:                           # a given focal: the direction of the same image point under it
        d = np.array([fit.focal_n * d[0], fit.focal_n * d[1], focal_n * d[2]])
        d /= np.linalg.norm(d)
    if abs(d[1]) > math.sin(math.radians(_PRIOR_TILT_MAX_DEG)):     # the tilt from level is asin|d_y|
        return level
    up = level - (level @ d) * d
    return up / np.linalg.norm(up)


def _up_evidence(fit: ManhattanFit) -> tuple[bool, float, str]:
    """(reliable, −log10 NFA of the evidence, why not) for the up direction of a fit."""
    sig = fit.significant
    if sig[0]:
        return True, float(-fit.log10_nfa[0]), ""
    if sig[1] and sig[2] and fit.focal_observed:
        return True, float(-max(fit.log10_nfa[1], fit.log10_nfa[2])), ""
    found = int(sig.sum())
    why = ("no vanishing point is supported beyond chance" if found == 0 else
           "only a horizontal vanishing point is supported, which does not fix the up direction")
    return False, 0.0, why


class ClassicalCalibrator:
    """Calibrates images from their vanishing points; no model file, deterministic (seeded RANSAC).

    ``lines``: the line-detector backend ("auto", "native", "pylsd", "opencv");
    ``params``: the vanishing-point search's tuning; ``horizon``: the horizon step's
    (``HorizonParams``); ``on_unreliable``: "flag"
    (default: return the prior camera marked ``reliable=False``) or "raise"
    (``NoVanishingPointsError``); ``ensemble``: seeded fits per image, the medoid horizon's
    returned (1: one fit; more are steadier on real photos, at that many times the cost).

    A known camera (a lens calibration): ``focal_px`` is the focal (the frame is fitted under it, the
    horizon follows from the zenith, the FoV is exact; ``focal_source`` "given"; a focal more than ~3 %
    off does more harm than good). A focal known only roughly (EXIF, a nominal lens): ``focal_sigma``, its
    relative 1-σ (σ of log f, within ``FOCAL_SIGMA_RANGE``), makes ``focal_px`` a prior that joins the
    vanishing points' focal instead (``focal_source`` "prior"; without ``focal_px`` it waits for
    ``with_camera``'s focal, and does nothing until then),
    and ``principal_point`` ``(cx, cy)`` px replaces the image centre, which every image-space
    output (``K``, ``zenith_vp``, ``horizon``, ``horizon_points``, ``vanishing_points``) then
    refers to: a cropped or off-centre sensor otherwise tilts the horizon and biases the focal
    (docs/classical.md). Both hold for every image calibrated, which must contain the point.
    ``raw``'s normalised numbers stay those of the fit, relative to the given point.

    ``exif`` (default True): with no ``focal_px``, the focal a photo file's EXIF records (its 35 mm
    equivalent, or its focal and sensor density; ``runtime.pipeline.exif``) is a prior of σ
    ``EXIF_FOCAL_SIGMA`` (``focal_source`` "exif"); the result's ``exif`` says what was found, used or
    ignored and why. Read from a path given to ``calibrate``, or passed in as ``exif=`` by a caller that
    read the file itself.
    """

    def __init__(self, lines: str = "auto", *, params: VPParams | None = None, on_unreliable: str = "flag",
                 horizon: HorizonParams | None = None, ensemble: int = 1, focal_px: float | None = None,
                 principal_point: tuple[float, float] | None = None, focal_sigma: float | None = None,
                 exif: bool = True) -> None:
        if on_unreliable not in ON_UNRELIABLE:
            raise InvalidOptionError(f"unknown on_unreliable {on_unreliable!r}; choose one of {ON_UNRELIABLE}.")
        if isinstance(ensemble, bool) or not isinstance(ensemble, int) or not 1 <= ensemble <= MAX_ENSEMBLE:
            raise InvalidOptionError(f"ensemble must be an integer from 1 to {MAX_ENSEMBLE}, got {ensemble!r}.")
        self.focal_px = None if focal_px is None else _positive_number(focal_px, "focal_px")
        self.principal_point = None if principal_point is None else _point(principal_point)
        self.focal_sigma = None if focal_sigma is None else _focal_sigma(focal_sigma)
        if not isinstance(exif, bool):
            raise InvalidOptionError(f"exif must be True or False, got {exif!r}.")
        self.exif = exif
        self.ensemble = ensemble
        self.lines_backend = resolve_backend(lines)
        for value, kind, name in ((params, VPParams, "params"), (horizon, HorizonParams, "horizon")):
            if value is not None and not isinstance(value, kind):
                raise InvalidOptionError(f"{name} must be a {kind.__name__} (or None for the defaults), "
                                         f"got {type(value).__name__}.")
        self.params = params or VPParams()
        self._horizon_given = horizon or HorizonParams()
        self.horizon_params = self._horizon_given
        if self.principal_point is not None:          # the Manhattan vote's distance is then from the true point
            self.horizon_params = replace(self.horizon_params, pp_sigma=min(self.horizon_params.pp_sigma, KNOWN_PP_SIGMA))
        self.on_unreliable = on_unreliable

    def with_camera(self, focal_px: float | None = None,
                    principal_point: tuple[float, float] | None = None) -> ClassicalCalibrator:
        """This calibrator with another known camera (None: not known), e.g. each image's own in an evaluation;
        its ``focal_sigma`` applies to that focal."""
        return ClassicalCalibrator(self.lines_backend, params=self.params, on_unreliable=self.on_unreliable,
                                   horizon=self._horizon_given, ensemble=self.ensemble, focal_px=focal_px,
                                   principal_point=principal_point, focal_sigma=self.focal_sigma, exif=self.exif)

    @property
    def reads_exif(self) -> bool:
        """Does a photo's EXIF focal count here (``exif`` on, no ``focal_px``)? Callers that decode a file
        themselves read its EXIF for ``calibrate(exif=)`` only then."""
        return self.exif and self.focal_px is None

    def calibrate(self, image: np.ndarray | str | Path, segments: np.ndarray | None = None,
                  exif: ExifFocal | ExifError | None | object = NOT_READ) -> ClassicalCalibration:
        """Calibrate one image (uint8 BGR array or path); ``segments`` ``[N, 4]`` px skip the detector;
        ``exif``: the file's EXIF as ``exif_reading`` gives it (None: the file has none), for an image
        passed as an array; by default a path's own is read, and an array has none read. Running out of
        memory on it is its InputTooLargeError (a batch goes on)."""
        with out_of_memory_is_this_inputs(image):
            return self._calibrate(image, segments, exif)

    def _calibrate(self, image, segments, exif) -> ClassicalCalibration:
        bgr = load_bgr(image)
        h, w = bgr.shape[:2]
        where = f" ({image})" if isinstance(image, (str, os.PathLike)) else ""
        shift, known = self._shift(w, h, where), self._known_focal(w, h, where)
        sigma, source, exif_note = self.focal_sigma, ("prior" if self.focal_sigma is not None else "given"), ""
        if self.reads_exif:
            if exif is NOT_READ and isinstance(image, (str, os.PathLike)):
                exif = exif_reading(image)
            if exif is not NOT_READ:
                known, exif_note = _exif_focal(exif, w, h)
                sigma, source = EXIF_FOCAL_SIGMA, "exif"
        held = known if sigma is None else None       # a prior leaves the frame's focal free
        if segments is None:
            segs, backend = detect_segments(bgr, self.lines_backend, return_backend=True)
        else:
            segs, backend = long_segments(segments), None
        # A known principal point: the fit runs on the segments moved so that it lies at the image centre
        # (where the method assumes it), and the image-space results are moved back.
        fitted = segs + np.tile(shift, 2) if shift is not None else segs
        members = [self._member(k, fitted, w, h, held, backend, known, sigma, source, exif_note)
                   for k in range(self.ensemble)]
        if shift is not None:
            members = [_moved(m, -shift, segs) for m in members]
        reliable = [m for m in members if m.reliable]
        if not reliable and self.on_unreliable == "raise":
            raise NoVanishingPointsError(
                f"{UNRELIABLE} in the {w}x{h} image{where}: {members[0].status.removeprefix(UNRELIABLE + ': ')}; the "
                "classical calibrator needs straight edges in two or three orthogonal directions (buildings, "
                "rooms, furniture): use a photo with such structure, or a network model (--model MODEL.onnx).")
        return _medoid(reliable) if reliable else members[0]

    def _shift(self, w: int, h: int, where: str) -> np.ndarray | None:
        """``[2]`` px from the known principal point to the image centre (None without one)."""
        if self.principal_point is None:
            return None
        cx, cy = self.principal_point
        if not (0 <= cx <= w and 0 <= cy <= h):
            raise InvalidOptionError(f"the principal point ({cx:g}, {cy:g}) lies outside the {w}x{h} image{where}; "
                                     "it is in pixels of this image, (0, 0) its top-left corner.")
        return np.array([w / 2 - cx, h / 2 - cy])

    def _known_focal(self, w: int, h: int, where: str) -> float | None:
        """The given focal, normalised (half the short side is 1), or None; one whose FoV across the short
        side is outside ~0.1°–179° is refused (the camera's angles would not be numbers), and so is a
        ``focal_sigma`` with no focal (it would silently do nothing)."""
        if self.focal_px is None:
            if self.focal_sigma is not None:
                raise InvalidOptionError(f"focal_sigma={self.focal_sigma:g} is the uncertainty of a given focal, and "
                                         "no focal_px is given: give focal_px too (or, for each image its own, "
                                         "with_camera(focal_px=...)).")
            return None
        f_n = self.focal_px / (min(w, h) / 2)
        if not KNOWN_FOCAL_RANGE[0] <= f_n <= KNOWN_FOCAL_RANGE[1]:
            raise InvalidOptionError(f"focal_px {self.focal_px:g} does not fit the {w}x{h} image{where}: it must be "
                                     f"{KNOWN_FOCAL_RANGE[0]:g}–{KNOWN_FOCAL_RANGE[1]:g} times half its short side "
                                     f"({min(w, h) / 2:g} px); give the focal in pixels of this image.")
        return f_n

    def calibrate_batch(self, images: list, segments: list | None = None, errors: str = "raise",
                        exif: list | None = None) -> list[ClassicalCalibration | SofiEdgeError]:
        """Calibrate several images; ``segments``: one ``[N, 4]`` (or None) each; ``exif``: one
        ``exif_reading`` each (None: that file has none), for images passed as arrays.

        ``errors="return"``: a failed input's slot holds its SofiEdgeError and the others go on.
        """
        if exif is None:
            return per_image(images, segments, errors, self.calibrate)
        if not isinstance(exif, (list, tuple)) or len(exif) != len(images):
            raise InvalidOptionError(f"exif must be a list of one reading per image ({len(images)}), "
                                     f"got {type(exif).__name__}.")
        readings = iter(exif)
        return per_image(images, segments, errors, lambda image, segs: self.calibrate(image, segs, next(readings)))

    def _member(self, k: int, segs: np.ndarray, w: int, h: int, held: float | None,
                *args: object) -> ClassicalCalibration:
        """The result of the ensemble's ``k``-th seed (``args``: ``_from_fit``'s after ``backend``)."""
        try:
            fit = fit_manhattan(segs, w, h, replace(self.params, seed=self.params.seed + k), held)
            return self._from_fit(fit, segs, w, h, *args)
        except (np.linalg.LinAlgError, OverflowError, FloatingPointError, ZeroDivisionError) as exc:
            # Segments that pass every check can still make the fit's equations singular or overflow
            # (crafted ones, thousands of pixels long on a tiny image): no structure the method can use.
            return self._from_fit(None, segs, w, h, *args, failure=f"the fit failed numerically ({exc})")

    def _from_fit(self, fit: ManhattanFit | None, segs: np.ndarray, w: int, h: int, backend: str | None,
                  known: float | None = None, sigma: float | None = None, source: str = "given",
                  exif_note: str = "", failure: str = "") -> ClassicalCalibration:
        if fit is None:
            ok, evidence = False, 0.0
            why = failure or (f"only {len(segs)} segment(s) longer than {C.MIN_LINE_LENGTH:g} px"
                              if len(segs) < MIN_FIT_SEGMENTS else
                              f"no valid vanishing-point hypothesis from the {len(segs)} segments (they are "
                              "parallel, or a few segments far longer than the image hold all the weight)")
        else:
            ok, evidence, why = _up_evidence(fit)
        hz = None
        if ok:
            hz = fit_horizon(fit, segs, w, h, self.params, self.horizon_params, known,
                             sigma if known is not None else None)
            up, focal_n = hz.up, hz.focal_n
            status = "ok" if hz.focal_observed else "ok, focal from the default FoV"
        else:
            up = _prior_up(fit, known)
            focal_n = known if known is not None else focal_from_fov(math.radians(self.params.prior_fov_deg), 2)
            status = f"{UNRELIABLE}: {why}"
        base = _camera(up, focal_n, w, h)
        values = {f.name: getattr(base, f.name) for f in fields(Calibration)}
        cls, score = self._line_labels(fit, len(segs))
        values.update(segments=np.asarray(segs, np.float32), line_class=cls, line_score=score, arch=ARCH,
                      model_file=None, protocol=PROTOCOL, lines_backend=backend, raw=base.raw | _raw(fit))
        quality: dict = {"reliable": ok, "status": status, "exif": exif_note}
        if fit is not None:
            frame, f_n = (_turn_frame(fit.directions, hz.up), hz.focal_n) if hz else (fit.directions, fit.focal_n)
            source = source if known is not None else \
                "vanishing points" if (ok and hz.focal_observed) else "default"
            quality.update(focal_source=source,
                           vanishing_points=_pixel_vps(frame, f_n * min(w, h) / 2, w, h),
                           vp_inliers=fit.inliers.astype(np.int64), vp_log10_nfa=fit.log10_nfa.copy(),
                           up_sigma_deg=fit.up_sigma_deg)
        if ok:
            sigma_h = hz.offset_sigma * min(w, h) / 2 / h          # as a fraction of the image height
            quality.update(horizon_sigma=sigma_h, horizon_rival=hz.rival, horizontal_vps=int(len(hz.vps)))
            quality["confidence"] = (min(evidence, _EVIDENCE_FULL) / _EVIDENCE_FULL
                                     * math.exp(-sigma_h / _HORIZON_SIGMA_SCALE) * (1.0 - min(hz.rival, 1.0))
                                     * (1.0 if hz.focal_observed else _DEFAULT_FOCAL_FACTOR))
        return ClassicalCalibration(**values, **quality)

    def _line_labels(self, fit: ManhattanFit | None, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Class ``[n]`` int8 (1 vertical: the zenith VP's, 2 horizontal: VPs 1–2, 0 other) and the
        agreement ``[n]`` float32 ``1 − sin²θ/sin²τ`` with the assigned VP (0 for other)."""
        if fit is None:
            return np.zeros(n, np.int8), np.zeros(n, np.float32)
        cls = np.select([fit.label == 0, fit.label > 0], [1, 2], 0).astype(np.int8)
        tau = math.sin(math.radians(self.params.threshold_deg))
        score = np.where(fit.label >= 0, np.clip(1 - (fit.sin_residual / tau) ** 2, 0, 1), 0)
        return cls, score.astype(np.float32)


def _exif_focal(reading: ExifFocal | ExifError | None, w: int, h: int) -> tuple[float | None, str]:
    """The normalised focal an EXIF reading gives the ``w`` × ``h`` image (None when it gives none) and the
    result's ``exif`` note: what was used, or why nothing."""
    if reading is None:
        return None, "none"
    if isinstance(reading, ExifError):
        return None, f"ignored: {reading}"
    if not isinstance(reading, ExifFocal):
        raise InvalidOptionError(f"exif must be an ExifFocal, an ExifError or None, got {type(reading).__name__}.")
    focal_px, how = reading.focal_px(w, h)
    if focal_px is None:
        return None, f"ignored: {how}"
    f_n = focal_px / (min(w, h) / 2)
    if not KNOWN_FOCAL_RANGE[0] <= f_n <= KNOWN_FOCAL_RANGE[1]:
        return None, f"ignored: {how} gives {focal_px:.4g} px, no focal of a {w}x{h} image"
    return f_n, f"{how}: {focal_px:.1f} px, a prior of σ {EXIF_FOCAL_SIGMA:g}"


def _positive_number(value, name: str) -> float:
    """``value`` as a finite float > 0, or InvalidOptionError naming ``name``."""
    v = finite_float(value)
    if v is None or v <= 0:
        raise InvalidOptionError(f"{name} must be a finite number of pixels > 0, got {value!r}.")
    return v


def _focal_sigma(value) -> float:
    """``value`` as a float within ``FOCAL_SIGMA_RANGE``, or InvalidOptionError."""
    v = finite_float(value)
    lo, hi = FOCAL_SIGMA_RANGE
    if v is None or not lo <= v <= hi:
        raise InvalidOptionError(f"focal_sigma must be a number from {lo:g} to {hi:g} (the focal's relative 1-σ: "
                                 f"0.1 for a focal known to about 10 %; hold an exact one: no focal_sigma), "
                                 f"got {value!r}.")
    return v


def _point(value) -> tuple[float, float]:
    """``value`` as two finite floats ``(cx, cy)``, or InvalidOptionError."""
    try:
        if isinstance(value, (AbstractSet, Mapping)):    # no order: {100, 200} unpacked as (200, 100)
            raise TypeError
        cx, cy = value
    except (TypeError, ValueError):
        raise InvalidOptionError(f"principal_point must be two numbers (cx, cy) in pixels, got {value!r}.") from None
    x, y = finite_float(cx), finite_float(cy)
    if x is None or y is None:
        raise InvalidOptionError(f"principal_point must be two finite numbers (cx, cy) in pixels, got {value!r}.")
    return x, y


def _moved(cal: ClassicalCalibration, d: np.ndarray, segments: np.ndarray) -> ClassicalCalibration:
    """``cal`` (fitted with the principal point at the image centre) with every image-space output moved by
    ``d`` ``[2]`` px — onto the true principal point — and ``segments``, the image's own, in place of the
    moved ones. Angles, the focal and the quality figures do not change."""
    def points(p: np.ndarray) -> np.ndarray:                # homogeneous rows (x, y, 1), or (dx, dy, 0) at infinity
        p = np.array(p, np.float64)
        p[..., :2] += p[..., 2:3] * d
        return p
    K = np.array(cal.K, np.float64)
    K[:2, 2] += d
    a, b, c = (float(v) for v in cal.horizon)
    horizon = np.array([a, b, c - a * d[0] - b * d[1]])   # a·(x − dx) + b·(y − dy) + c = 0
    w, h = cal.image_size
    return replace(cal, K=K, zenith_vp=points(cal.zenith_vp), horizon=horizon,
                   horizon_points=horizon_border_points(horizon, w, h), vanishing_points=points(cal.vanishing_points),
                   segments=np.asarray(segments, np.float32))


def _medoid(results: list[ClassicalCalibration]) -> ClassicalCalibration:
    """The result whose horizon heights at the left and right borders are nearest (in the larger of the
    two differences, the benchmarks' horizon error) to the results' median heights; the first on ties
    (or when no horizon crosses both side borders: a camera rolled by 90°)."""
    if len(results) == 1:
        return results[0]
    lines = np.array([r.horizon for r in results], np.float64)                      # [R, 3], b ≥ 0
    width = float(results[0].image_size[0])
    crossing = lines[:, 1] > 1e-9
    if not crossing.any():
        return results[0]
    b = np.where(crossing, lines[:, 1], 1.0)[:, None]
    heights = -(lines[:, 2:3] + lines[:, 0:1] * np.array([[0.0, width]])) / b        # [R, 2] px
    gap = np.where(crossing, np.abs(heights - np.median(heights[crossing], axis=0)).max(axis=1), np.inf)
    # Ties (two members are always equally far from their median) within rounding go to the first.
    return results[int(np.flatnonzero(gap <= gap.min() * (1 + 1e-9) + 1e-9)[0])]


def _raw(fit: ManhattanFit | None) -> dict[str, np.ndarray]:
    """The fit's own numbers for ``Calibration.raw`` (beside the equivalent network outputs)."""
    if fit is None:
        return {}
    return {"vp_directions": fit.directions.copy(), "vp_normalised": vps_of(fit.directions, fit.focal_n),
            "focal_n": np.array([fit.focal_n]), "focal_sigma": np.array([fit.focal_sigma])}
