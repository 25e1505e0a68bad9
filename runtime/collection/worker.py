"""The calibrator actor of a collection run: opens the model once, turns batches of inputs into rows.

Ray Data constructs one ``CalibratorWorker`` per actor of the pool and calls it on
batches (``{"index", "input", "path"[, "bytes"]}`` columns). Decoding and line
detection happen here, on the worker. Each input gets exactly one row: a bad input
(unreadable, no segments, no vanishing points, or anything else raised while
calibrating it) becomes an error row and the rest of the batch goes on — the same
per-input outcome as ``sofi-edge calibrate`` without ``--ray``.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runtime.collection.rows import KEY, error_row, result_row, rows_to_table
from runtime.errors import CollectionError
from runtime.pipeline.exif import ExifError, exif_reading
from runtime.pipeline.image import MAX_PIXELS, decode_image, load_bgr

MODEL_CACHE = "sofi-edge-models"


def decode_bytes(key: str, data: bytes | None, max_pixels: int | None = MAX_PIXELS) -> np.ndarray:
    """BGR image from encoded bytes, with ``load_bgr``'s pixel limit and messages."""
    return decode_image(np.frombuffer(data or b"", dtype=np.uint8), key, max_pixels)


def shipped_path(digest: str) -> Path:
    """Where this node keeps a shipped model's copy."""
    return Path(tempfile.gettempdir()) / MODEL_CACHE / f"{digest}.onnx"


def materialise_model(data: bytes, digest: str) -> Path:
    """The shipped model's bytes as a file in this node's temp folder, named by digest (written once)."""
    final = shipped_path(digest)
    folder = final.parent
    folder.mkdir(parents=True, exist_ok=True)
    if not final.is_file() or final.stat().st_size != len(data):
        if hashlib.sha256(data).hexdigest() != digest:
            raise CollectionError("the shipped model bytes do not match their digest; rerun the job.")
        tmp = folder / f".{digest}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, final)             # actors on the same node may race; each rename is whole
    return final


def make_calibrator(model: str | None, model_path: Path | None, threads: int, options: dict[str, Any]):
    """The classical calibrator (``model`` None) or ``Calibrator`` on ``model_path`` with ``threads``."""
    if model is None:
        from runtime.classical.calibrator import ClassicalCalibrator
        opts = {"on_unreliable": "raise"} | options       # as the CLI: an unreliable image is a failed input
        return ClassicalCalibrator(**opts)
    from runtime.pipeline.calibrator import Calibrator
    opts = dict(options)
    providers = opts.pop("providers", None)
    return Calibrator(model_path, providers, threads, **opts)


class CalibratorWorker:
    """Callable class for ``Dataset.map_batches``: a batch of inputs → a ``pyarrow.Table`` of rows.

    ``model``: the model path as the user gave it (None: classical), recorded in the rows;
    ``model_ref``: ``(ObjectRef of the bytes, sha256)`` when the model is shipped through the
    object store, else None (the path must then exist on every node).
    """

    def __init__(self, model: str | None, model_ref: tuple | None, threads: int, options: dict[str, Any],
                 include_lines: bool, max_pixels: int | None = MAX_PIXELS) -> None:
        cv2.setNumThreads(max(1, int(threads)))       # OpenCV's pool would otherwise use every core
        path = None
        if model is not None:
            if model_ref is not None:
                import ray
                ref, digest = model_ref
                path = materialise_model(ray.get(ref), digest)
            else:
                path = Path(model)
        self.model, self.path = model, path
        self.include_lines, self.max_pixels = include_lines, max_pixels
        self.calibrator = make_calibrator(model, path, threads, options)

    @staticmethod
    def _exif(source) -> Any:
        """The EXIF reading of an input's bytes or of its file; whatever goes wrong in it is that input's
        metadata's error (a value), not the batch's."""
        try:
            return exif_reading(bytes(source) if isinstance(source, (bytes, bytearray, memoryview)) else str(source))
        except Exception as exc:        # noqa: BLE001 — the photo is calibrated without its EXIF
            return ExifError(f"its EXIF could not be read ({type(exc).__name__}: {exc})")

    def _row(self, key: str, index: int | None, result) -> dict[str, Any]:
        if isinstance(result, BaseException):
            if self.path is not None and self.model is not None and str(self.path) != self.model:
                # A model error names the node's shipped copy: the user knows the model by their path.
                return error_row(key, index, str(result).replace(str(self.path), self.model), type(result).__name__)
            return error_row(key, index, result)
        try:
            d = result.to_dict(include_lines=self.include_lines)
            if self.model is not None:
                d["model"]["file"] = self.model        # the user's path, not a shipped copy's
            return result_row(key, index, d)
        except Exception as exc:        # noqa: BLE001 — a result that makes no row is that input's error
            return error_row(key, index, exc)

    def __call__(self, batch: dict[str, np.ndarray]):
        keys = [str(k) for k in batch["input"]]
        indices = [None if int(i) < 0 else int(i) for i in batch["index"]]
        blobs = batch.get("bytes")
        images: list = []
        for j, key in enumerate(keys):
            try:
                images.append(decode_bytes(key, blobs[j], self.max_pixels) if blobs is not None
                              else load_bgr(batch["path"][j], self.max_pixels))
            except Exception as exc:        # noqa: BLE001 — whatever decoding one input raises is its row
                images.append(exc)
        good = [j for j, img in enumerate(images) if not isinstance(img, BaseException)]
        results: list = list(images)
        # The classical calibrator takes a photo's EXIF focal as a prior, as `sofi-edge calibrate` does.
        readings = [self._exif(blobs[j] if blobs is not None else batch["path"][j]) for j in good] \
            if getattr(self.calibrator, "reads_exif", False) else None
        try:
            together = {} if readings is None else {"exif": readings}
            for j, res in zip(good, self.calibrator.calibrate_batch([images[j] for j in good], errors="return",
                                                                    **together)):
                results[j] = res
        except Exception:
            # Something outside the calibrators' per-input errors: isolate it to the input that raised it.
            for i, j in enumerate(good):
                one = {} if readings is None else {"exif": [readings[i]]}
                try:
                    results[j] = self.calibrator.calibrate_batch([images[j]], errors="return", **one)[0]
                except Exception as exc:        # noqa: BLE001 — one row per input, whatever went wrong
                    results[j] = exc
        return self._table([self._safe_row(k, i, r) for k, i, r in zip(keys, indices, results)])

    def _safe_row(self, key: str, index: int | None, result) -> dict[str, Any]:
        """``_row``, or an error row naming what went wrong in it: an exception here failed the whole task,
        which Ray retried and the run then recorded as a worker that died (a native crash)."""
        try:
            return self._row(key, index, result)
        except Exception as exc:        # noqa: BLE001 — one row per input, and the cause in it
            return error_row(key, index, f"{key}: its row could not be made ({type(exc).__name__}: {exc})",
                             type(exc).__name__)

    @staticmethod
    def _table(rows: list[dict[str, Any]]):
        """The batch's table; a row that the schema refuses becomes its input's error row, the others stay."""
        try:
            return rows_to_table(rows)
        except Exception:               # noqa: BLE001 — find the row, keep the rest
            kept = []
            for row in rows:
                try:
                    rows_to_table([row])
                    kept.append(row)
                except Exception as exc:        # noqa: BLE001
                    kept.append(error_row(row[KEY], row.get("index"), f"{row[KEY]}: its row could not be "
                                          f"stored ({type(exc).__name__}: {exc})", type(exc).__name__))
            return rows_to_table(kept)
