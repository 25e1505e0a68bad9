"""Evaluate a calibrator on a dataset: per-image official errors, summary, cumulative-error plot.

A predictor is anything with ``calibrate(image_bgr, segments=None) -> Calibration``
(``runtime.Calibrator``, ``LayerCalibrator``, ``runtime.classical.calibrator.ClassicalCalibrator``).
The errors come from the Calibration — ``up`` (up direction, pitch, roll), ``vfov``
(FoV of the full image height, the official ``fovy`` ground truth) and ``horizon``
(the network's horizon head) — with the official formulas of ``runtime.evaluation.metrics``.

Image protocol: the official loaders resize the whole image for GSV and Holicity
(``resize``) and centre-crop HLW (``crop``); ``DEFAULT_PROTOCOL`` follows them and
uses ``crop`` for synthetic sets (identical to ``resize`` for square images, and
right for non-square ones). Either way the lines are normalised by the short side.
"""
from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from runtime.evaluation import metrics as M
from runtime.pipeline.calibration import Calibration
from runtime.evaluation.datasets import Item, read_segments
from runtime.pipeline.decode import decode_outputs
from runtime.errors import EvaluationError, SofiEdgeError
from runtime.pipeline.exif import exif_reading
from runtime.pipeline.files import encoded_image, replace_file
from runtime.pipeline.image import load_bgr

LAYERS: dict[str, int | None] = {"final": None, "aux4": 4}
# ECD and YUD have no official network loader: their photos are not square (ECD's include portraits), and
# `resize` would stretch the image while the lines are normalised by the short side, so SOFI would sample its
# line features off the image (reference: centre-crop arbitrary photos).
DEFAULT_PROTOCOL: dict[str, str] = {"gsv": "resize", "holicity": "resize", "hlw": "crop", "synthetic": "crop",
                                    "ecd": "crop", "yud": "crop"}
# How each dataset's horizon AUC is integrated in the tables it is compared with: SOFI's results.py
# (``AA()``, a step) for its own datasets, Lezama's calc_auc.m (trapezoid) for the horizon benchmarks.
DEFAULT_AUC: dict[str, str] = {"gsv": "step", "holicity": "step", "hlw": "step", "synthetic": "step",
                               "ecd": "trapezoid", "yud": "trapezoid"}
VALUE_COLUMNS: tuple[str, ...] = ("pred-pitch", "pred-roll", "pred-fovy", "gt-pitch", "gt-roll", "gt-fovy")
CSV_COLUMNS: tuple[str, ...] = ("filename", *M.ERROR_COLUMNS, *VALUE_COLUMNS, "num-segs", "seconds",
                                 "subset", "confidence", "reliable", "focal-source", "exif")
CONFIDENT_FRACTION = 0.8     # the summary's AUC of the most confident 80 % (predictors with a confidence)
ANGLE_XMAX = 10.0        # degrees shown in the angle panel of the plot
CSV_NAME, SUMMARY_NAME, PLOT_NAME = "per_image.csv", "summary.json", "cumulative_errors.png"


class LayerCalibrator:
    """A ``Calibrator`` whose result is decoded from decoder layer ``layer`` (outputs ``KEY_aux{layer}``).

    The official GSV/Holicity numbers are layer 4's (``aux4``, reference/sofi.md §3.4);
    the model must have been exported with ``sofi-edge export --aux``.
    """

    def __init__(self, calibrator, layer: int) -> None:
        spec = calibrator.spec
        if spec.aux_layers <= layer:
            raise EvaluationError(
                f"{calibrator.model.path} has {spec.aux_layers} auxiliary decoder outputs, so layer aux{layer} "
                "cannot be decoded; re-export it with `sofi-edge export ... --aux`, or use --layer final.")
        self.calibrator, self.layer, self.spec = calibrator, layer, spec

    @property
    def lines_backend(self) -> str:
        return self.calibrator.lines_backend

    def calibrate(self, image, segments: np.ndarray | None = None) -> Calibration:
        cal = self.calibrator.calibrate(image, segments)
        w, h = cal.image_size
        out = decode_outputs(self.spec.arch, cal.raw, w, h, protocol=cal.protocol, segments=cal.segments,
                             layer=self.layer, semantics=self.spec.output_semantics or None,
                             model_file=cal.model_file, lines_backend=cal.lines_backend)
        out.engine = cal.engine                      # the same network run, only another layer decoded
        return out


def load_predictor(model: str, layer: str = "final", *, lines: str = "auto", **calibrator_args):
    """``model`` = an exported ONNX file (``runtime.Calibrator`` with ``calibrator_args``) or "classical"."""
    if layer not in LAYERS:
        raise EvaluationError(f"unknown layer {layer!r}; choose one of {tuple(LAYERS)}.")
    if model == "classical":
        if layer != "final":
            raise EvaluationError("the classical calibrator has no decoder layers; use --layer final.")
        try:
            from runtime.classical.calibrator import ClassicalCalibrator
        except ImportError as exc:
            raise EvaluationError(f"the classical calibrator (runtime/classical.py) is not available ({exc}); "
                                  "pass an exported model with --model MODEL.onnx.") from None
        return ClassicalCalibrator(lines=lines, **calibrator_args)   # params (the seed), ensemble
    from runtime.pipeline.calibrator import Calibrator

    calibrator = Calibrator(model, lines=lines, **calibrator_args)
    return calibrator if LAYERS[layer] is None else LayerCalibrator(calibrator, LAYERS[layer])


def image_errors(cal: Calibration, item: Item, width: int, height: int) -> dict[str, float]:
    """The official errors (``M.ERROR_COLUMNS``) and the compared values (``VALUE_COLUMNS``) of one image.

    Pitch/roll values use the official decomposition (roll = −CSV roll), FoV is vertical, all in degrees.
    """
    gt = item.gt
    row = {"hl-err": M.horizon_error(M.horizon_y_pixels(cal.horizon, width, height),
                                     gt.horizon_y(width, height), height)}
    if gt.has_camera:
        up, _, fovy = gt.camera(width, height)
        row["angle-err"], row["pitch-err"], row["roll-err"] = M.up_vector_errors(cal.up, up)
        row["fovy-err"] = M.fovy_error(cal.vfov, math.degrees(fovy))
        gt_pitch, gt_roll = M.decompose_up_vector(up)
        pred = cal.up if float(np.dot(cal.up, up)) >= 0 else -cal.up
        pred_pitch, pred_roll = M.decompose_up_vector(pred)
        row.update({"pred-pitch": math.degrees(pred_pitch), "pred-roll": math.degrees(pred_roll),
                    "pred-fovy": float(cal.vfov), "gt-pitch": math.degrees(gt_pitch),
                    "gt-roll": math.degrees(gt_roll), "gt-fovy": math.degrees(fovy)})
    return row


@dataclass
class EvalRun:
    """Per-image rows (``CSV_COLUMNS`` keys), failures ``(name, message)`` with each one's subset
    (``failure_subsets``, in the same order) and the loop's wall time."""

    rows: list[dict] = field(default_factory=list)
    failures: list[tuple[str, str]] = field(default_factory=list)
    failure_subsets: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def fail(self, item: Item, message: str) -> None:
        self.failures.append((item.name, message))
        self.failure_subsets.append(item.subset)


def dataset_camera(item: Item, width: int, height: int) -> dict[str, float | tuple[float, float] | None]:
    """The camera ``item``'s annotation gives, as ``ClassicalCalibrator.with_camera`` keywords: the focal
    (GSV, synthetic, YUD; Holicity's from its vertical FoV) and the principal point (YUD; else the centre)."""
    gt = item.gt
    if not gt.has_camera:
        raise EvaluationError(f"{item.name}: the annotation has no camera (only a horizon), so --camera dataset "
                              "cannot give it one; evaluate it blind.")
    focal = gt.focal_px if gt.focal_px is not None else (height / 2) / math.tan(math.radians(gt.fov) / 2)
    return {"focal_px": float(focal), "principal_point": gt.principal_point}


def evaluate(items: list[Item], predictor, *, official_lines: bool = False,
             progress: Callable[[str], None] | None = None, camera: str | None = None) -> EvalRun:
    """Run ``predictor`` on every item; an image that fails (unreadable, no segments…) is recorded, not fatal.

    ``camera="dataset"``: each image is calibrated with the camera its annotation gives (``dataset_camera``;
    a predictor with ``with_camera``, the classical calibrator) — the calibrated-camera protocol."""
    if camera not in (None, "dataset"):
        raise EvaluationError(f"unknown camera {camera!r}; choose 'dataset' or None.")
    if camera and not hasattr(predictor, "with_camera"):
        raise EvaluationError("--camera dataset is for the classical calibrator; a network estimates its camera.")
    run = EvalRun()
    start = time.perf_counter()
    for item in items:
        if item.problem:                                # its annotation was unreadable: a failure, not a score
            run.fail(item, item.problem)
            if progress is not None:
                progress(item.name)
            continue
        try:
            image = load_bgr(item.image)
            segments = read_segments(item.lines) if official_lines else None
            use = predictor.with_camera(**dataset_camera(item, image.shape[1], image.shape[0])) if camera else predictor
            # The classical calibrator takes the photo's EXIF focal as a prior, as on `sofi-edge calibrate`.
            hint = {"exif": exif_reading(item.image)} if getattr(use, "reads_exif", False) else {}
            t0 = time.perf_counter()
            cal = use.calibrate(image, segments, **hint)
            seconds = time.perf_counter() - t0
            h, w = image.shape[:2]
            errors = image_errors(cal, item, w, h)
            if bad := sorted(k for k, v in errors.items() if not math.isfinite(v)):
                # An annotation or a result beyond what the formulas hold; a NaN would poison every statistic.
                what = "is not a finite number" if len(bad) == 1 else "are not finite numbers"
                raise EvaluationError(f"{item.name}: {', '.join(bad)} {what} (the annotation or the result is out "
                                      "of range); the image is counted as a miss.")
            row = {"filename": str(Path(item.name).with_suffix("")), **errors,
                   "num-segs": int(len(cal.segments)), "seconds": seconds, "subset": item.subset}
            if hasattr(cal, "confidence"):              # the classical calibrator's quality fields
                row.update({"confidence": float(cal.confidence), "reliable": int(bool(cal.reliable)),
                            "focal-source": cal.focal_source,       # "exif" where the photo's EXIF focal was used
                            "exif": cal.exif})                      # what its EXIF said, used or ignored and why
            run.rows.append(row)
        except (SofiEdgeError, cv2.error, OSError, ValueError) as exc:
            run.fail(item, str(exc))
        except MemoryError:                             # this image (or its line file) only: the others go on
            run.fail(item, "out of memory while evaluating this image")
        if progress is not None:
            progress(item.name)
    run.seconds = time.perf_counter() - start
    return run


def _scored(run: EvalRun) -> list[dict]:
    """Every listed image's horizon error and subset: the rows, and each failure as a miss (an infinite
    error) — the protocol gives every image an error, so an image that fails must lower the AUC, not
    leave it."""
    return [*run.rows, *({"hl-err": math.inf, "subset": subset} for subset in run.failure_subsets)]


def summarize(run: EvalRun, auc_rule: str = "step", **meta) -> dict:
    """Mean/std/median/max of every error column present (the images that ran), horizon AUC at
    ``M.THRESHOLDS`` by ``auc_rule`` (``M.AUC_RULES``) over every listed image — failures count as
    misses; ``auc_ran`` is over the images that ran only — timing and ``meta``."""
    if auc_rule not in M.AUC_RULES:
        raise EvaluationError(f"unknown AUC rule {auc_rule!r}; choose one of {tuple(M.AUC_RULES)}.")
    area = M.AUC_RULES[auc_rule]
    errors = {}
    for col in M.ERROR_COLUMNS:
        values = [r[col] for r in run.rows if col in r]
        if values:
            errors[col] = M.statistics(np.array(values))
    scored = _scored(run)
    hl, ran = np.array([r["hl-err"] for r in scored]), np.array([r["hl-err"] for r in run.rows])
    n = len(run.rows)
    return {**meta, "auc_rule": auc_rule, "images": n, "failed": len(run.failures),
            "failures": [{"image": name, "error": msg} for name, msg in run.failures],
            "errors": errors, "auc": {f"{t:.2f}": area(hl, t) for t in M.THRESHOLDS},
            "auc_ran": {f"{t:.2f}": area(ran, t) for t in M.THRESHOLDS},
            "subsets": subset_aucs(scored, auc_rule),
            "confidence": confidence_summary(run.rows, auc_rule=auc_rule, misses=len(run.failures)),
            "seconds": run.seconds, "images_per_s": n / run.seconds if run.seconds > 0 else None,
            "calibrate_ms_median": 1000 * float(np.median([r["seconds"] for r in run.rows])) if n else None}


def subset_aucs(rows: list[dict], auc_rule: str = "step") -> dict[str, dict]:
    """Horizon AUC@0.25 and image count per named subset (e.g. ECD's Lezama train/test split); a row with
    an infinite error (a failed image) counts, as a miss."""
    groups: dict[str, list[float]] = {}
    for r in rows:                                    # one pass: a crafted split may name a subset per row
        if r.get("subset"):
            groups.setdefault(r["subset"], []).append(r["hl-err"])
    return {name: {"images": len(groups[name]), "auc@0.25": M.AUC_RULES[auc_rule](np.array(groups[name]), 0.25)}
            for name in sorted(groups)}


def confidence_summary(rows: list[dict], fraction: float = CONFIDENT_FRACTION, *, auc_rule: str = "step",
                       misses: int = 0) -> dict | None:
    """Does the confidence rank the results? AUC@0.25 of the most confident ``fraction`` beside all, where
    the large errors (> 0.1 of the height) fall, and how many were flagged unreliable (None without one).
    ``misses`` failed images count as the least confident results, each a large error."""
    if not rows or any("confidence" not in r for r in rows):
        return None
    area = M.AUC_RULES[auc_rule]
    conf = np.array([r["confidence"] for r in rows] + [-math.inf] * misses)
    hl = np.array([r["hl-err"] for r in rows] + [math.inf] * misses)
    order = np.argsort(-conf, kind="stable")
    k = int(round(fraction * len(hl)))
    big = hl > 0.1
    return {"fraction": fraction, "auc@0.25_confident": area(hl[order[:k]], 0.25),
            "auc@0.25_all": area(hl, 0.25), "large_errors": int(big.sum()),
            "large_errors_in_least_confident": int(big[order[k:]].sum()),
            "unreliable": int(sum(not r["reliable"] for r in rows))}


FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")   # a cell a spreadsheet runs as a formula (OWASP's list)


def spreadsheet_text(text: str) -> str:
    """``text`` as a CSV cell that a spreadsheet shows and never evaluates: one that starts like a formula
    (a dataset's file name ``=HYPERLINK(…)``) gets a leading ``'``, which spreadsheets hide."""
    return "'" + text if text.startswith(FORMULA_STARTS) else text


def _cell(value: object) -> object:
    if isinstance(value, float):
        return repr(value)
    return spreadsheet_text(value) if isinstance(value, str) else value


def write_csv(rows: list[dict], path: Path) -> None:
    """``per_image.csv``: floats written exactly (``repr``), text cells safe to open in a spreadsheet (the
    names come from the dataset's files, which the user did not write)."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(CSV_COLUMNS)
    for r in rows:
        writer.writerow([_cell(r.get(c, "")) for c in CSV_COLUMNS])
    replace_file(path, text.getvalue().encode("utf-8", "surrogateescape"))   # a name's own bytes


# --------------------------------------------------------------------------- plot (OpenCV only)

_PANEL = (640, 480)                      # W, H px
_MARGIN = (72, 24, 40, 56)               # left, right, top, bottom
_COLORS = [(40, 40, 220), (200, 120, 30), (40, 160, 40), (160, 40, 160)]   # BGR


def _cdf_points(errors: np.ndarray, xmax: float, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """Pixel polyline ``[P, 2]`` of the empirical CDF step curve of ``errors`` on [0, xmax]."""
    e = np.sort(np.asarray(errors, float))
    n = len(e)
    e = e[e <= xmax]
    k = len(e)
    steps = np.arange(1, k + 1) / n
    xs = np.concatenate([[0.0], np.repeat(e, 2), [xmax]])
    ys = np.concatenate([[0.0], np.stack([steps - 1 / n, steps], 1).ravel(), [k / n]])
    px = x0 + xs / xmax * w
    py = y0 + h - ys * h
    return np.round(np.stack([px, py], 1) * 16).astype(np.int32)


def cdf_panel(curves: list[tuple[str, np.ndarray]], xmax: float, xlabel: str, title: str) -> np.ndarray:
    """One white ``[480, 640, 3]`` panel: cumulative fraction of images vs. error, one curve per entry."""
    W, H = _PANEL
    left, right, top, bottom = _MARGIN
    img = np.full((H, W, 3), 255, np.uint8)
    w, h = W - left - right, H - top - bottom
    font, grey = cv2.FONT_HERSHEY_SIMPLEX, (200, 200, 200)
    for i in range(11):
        x = left + round(i * w / 10)
        y = top + round(i * h / 10)
        cv2.line(img, (x, top), (x, top + h), grey, 1)
        cv2.line(img, (left, y), (left + w, y), grey, 1)
        if i % 2 == 0:
            value = xmax * i / 10
            label = f"{value:.2f}" if xmax < 1 else f"{value:g}"
            cv2.putText(img, label, (x - 14, top + h + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
            cv2.putText(img, f"{100 - 10 * i}%", (left - 42, y + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + w, top + h), (0, 0, 0), 1)
    for j, (label, errors) in enumerate(curves):
        if len(errors) == 0:
            continue
        color = _COLORS[j % len(_COLORS)]
        cv2.polylines(img, [_cdf_points(errors, xmax, left, top, w, h)], False, color, 2, cv2.LINE_AA, 4)
        cv2.line(img, (left + w - 200, top + h - 20 - 18 * j), (left + w - 180, top + h - 20 - 18 * j), color, 2)
        cv2.putText(img, label, (left + w - 175, top + h - 16 - 18 * j), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, top - 14), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (left + w // 2 - 4 * len(xlabel), H - 12), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def plot_cumulative(rows: list[dict], summary: dict, path: Path, misses: int = 0) -> None:
    """The horizon-error CDF on [0, 0.25] (``misses`` failed images among its fractions, never reached)
    and, with a camera GT, the angle errors on [0°, 10°] of the images that ran, as one PNG."""
    hl = np.array([r["hl-err"] for r in rows] + [math.inf] * misses)
    auc = summary["auc"].get("0.25", float("nan"))
    failed = f" ({misses} failed)" if misses else ""
    panels = [cdf_panel([(f"horizon  AUC@0.25 {auc:.2f}", hl)], 0.25, "horizon error / image height",
                        f"{summary.get('dataset', '')}: {len(hl)} images{failed}")]
    if rows and "angle-err" in rows[0]:
        curves = [(name, np.array([r[col] for r in rows])) for name, col in
                  (("up direction", "angle-err"), ("pitch", "pitch-err"), ("roll", "roll-err"), ("FoV", "fovy-err"))]
        panels.append(cdf_panel(curves, ANGLE_XMAX, "error (degrees)", "camera errors"))
    try:                                               # not cv2.imwrite: it crashes on a name that is not UTF-8
        replace_file(path, encoded_image(path, np.hstack(panels)))
    except OSError as exc:
        raise EvaluationError(f"cannot write {path} ({exc.strerror or exc}); check the --out folder.") from None


def _json_numbers(value):
    """``value`` with every float that is not finite (NaN, ±inf) as None, in nested dicts and lists."""
    if isinstance(value, dict):
        return {k: _json_numbers(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_numbers(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def write_outputs(run: EvalRun, summary: dict, out: Path) -> dict[str, Path]:
    """``per_image.csv``, ``summary.json`` and ``cumulative_errors.png`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / CSV_NAME, "summary": out / SUMMARY_NAME, "plot": out / PLOT_NAME}
    write_csv(run.rows, paths["csv"])
    # Strict JSON: an undefined figure (an AUC over no image) is null, not NaN, which JSON parsers refuse.
    replace_file(paths["summary"], json.dumps(_json_numbers(summary), indent=1, allow_nan=False).encode())
    plot_cumulative(run.rows, summary, paths["plot"], misses=len(run.failures))
    return paths
