"""The one-call API: image → lines → queries → network → camera.

>>> cal = Calibrator("sofi.onnx").calibrate("photo.jpg")
>>> cal.pitch, cal.roll, cal.vfov, cal.to_dict()
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from runtime.archs import IMAGE
from runtime.pipeline.calibration import Calibration, per_image
from runtime.pipeline.decode import decode_outputs
from runtime.errors import (InvalidOptionError, ModelRunError, NoSegmentsError, OutputValueError,
                            SofiEdgeError)
from runtime.pipeline.image import DEFAULT_IMAGE_PROTOCOL, MAX_PIXELS, PROTOCOLS, load_bgr, network_input, out_of_memory_is_this_inputs
from runtime.pipeline.lines import detect_segments, filter_segments, resolve_backend
from runtime.pipeline.queries import DEFAULT_SELECTION, MAX_SEED, SELECTIONS, LineQueries, build_queries, stack_queries
from runtime.pipeline.engines import Engine, open_engine
from runtime.pipeline.limits import check_max_pixels, check_threads, is_integer


class Calibrator:
    """A model opened once, calibrating images one at a time or in batches.

    ``providers``: None/"auto" (CUDA when onnxruntime-gpu sees a device, else CPU),
    "cpu", "cuda" or a list of ORT provider names; ``threads``: intra-op threads.
    ``protocol``: "crop" (default, the official HLW protocol) or "resize" (the GSV
    loader, stretches non-square images). ``selection``: "longest" (the 512 longest
    segments in detection order, deterministic) or "official" (512 drawn with
    replacement, weighted by length, from ``seed``). ``lines``: the line-detector
    backend ("auto", "native", "pylsd", "opencv"). ``custom_ops``: see ``open_model``.
    ``engine``: "auto" (the measured rule of ``runtime.pipeline.engines.choice``), "onnxruntime" or
    "openvino" (the ``openvino`` extra); ``self.engine`` names the one picked and
    ``self.engine_reason`` says why. ``precision``: "f32", or "bf16" on OpenVINO where the
    CPU has AVX512_BF16/AMX (refused elsewhere).
    ``max_pixels``: larger images are refused before decoding (None: no limit).
    """

    def __init__(self, model_path: str | Path, providers: str | list[str] | None = None,
                 threads: int | None = None, *, protocol: str = DEFAULT_IMAGE_PROTOCOL,
                 selection: str = DEFAULT_SELECTION,
                 seed: int | None = 0, lines: str = "auto", custom_ops: str | Path | None = "auto",
                 engine: str = "auto", precision: str = "f32",
                 max_pixels: int | None = MAX_PIXELS) -> None:
        if protocol not in PROTOCOLS:
            raise InvalidOptionError(f"unknown image protocol {protocol!r}; choose one of {PROTOCOLS}.")
        if selection not in SELECTIONS:
            raise InvalidOptionError(f"unknown segment selection {selection!r}; choose one of {SELECTIONS}.")
        if seed is not None and not (is_integer(seed) and 0 <= seed <= MAX_SEED):
            raise InvalidOptionError(f"seed must be None or an integer from 0 to 2^32 - 1 (numpy's RandomState, "
                                     f"as the official loaders draw), got {seed!r}.")
        self.max_pixels = check_max_pixels(max_pixels)
        opened = open_engine(model_path, engine, providers, check_threads(threads), custom_ops, precision)
        self.model: Engine = opened.engine
        self.engine: str = opened.engine.name
        self.engine_reason: str = opened.reason
        self.spec = self.model.spec
        self.protocol, self.selection, self.seed = protocol, selection, seed
        self.lines_backend = resolve_backend(lines)

    @property
    def providers(self) -> list[str]:
        return self.model.providers

    def _prepare(self, image, segments) -> tuple[np.ndarray, np.ndarray, LineQueries, str | None, tuple[int, int]]:
        """One image's network input ``[3, S, S]``, its selected segments ``[K, 4]`` px, queries,
        the detector used (None for given segments) and its size (W, H)."""
        with out_of_memory_is_this_inputs(image):   # this input is too large for this machine, not the batch
            return self._prepare_image(image, segments)

    def _prepare_image(self, image, segments):
        bgr = load_bgr(image, self.max_pixels)
        h, w = bgr.shape[:2]
        if segments is None:
            segs_px, backend = detect_segments(bgr, self.lines_backend, min_length=self.spec.min_line_length,
                                               return_backend=True)
        else:
            segs_px, backend = filter_segments(segments, self.spec.min_line_length), None
        if len(segs_px) == 0:
            where = f" ({image})" if isinstance(image, (str, os.PathLike)) else ""
            found = f"the {backend} line detector found" if backend else "the given segments have"
            raise NoSegmentsError(
                f"{found} no segment longer than {self.spec.min_line_length:g} px in the {w}x{h} image{where}; "
                "the networks need line segments: use a sharper or larger photo with straight edges.")
        queries = build_queries(segs_px, w, h, self.spec.num_lines, self.selection, self.seed)
        tensor = network_input(bgr, self.spec.input_size, self.spec.mean, self.spec.std, self.protocol)
        return tensor, segs_px[queries.index], queries, backend, (w, h)

    def _run(self, tensors: list[np.ndarray], queries: list[LineQueries]) -> dict[str, np.ndarray]:
        try:
            outputs = self._run_session(tensors, queries)
            self.spec.check_arrays(outputs, len(tensors), str(self.model.path))
            return outputs
        except SofiEdgeError:
            raise
        except Exception as exc:
            if type(exc).__module__.split(".")[0] not in ("onnxruntime", "openvino"):
                raise
            # The engine's own errors (onnxruntime's Fail, InvalidArgument, ...; OpenVINO's): the model,
            # not this image, is at fault.
            why = " ".join(str(exc).split())
            raise ModelRunError(f"{self.model.path}: {self.engine} cannot run this model ({why[:600]}); the file "
                                "is malformed or was not written by `sofi-edge export`: re-export it") from None

    def _run_session(self, tensors: list[np.ndarray], queries: list[LineQueries]) -> dict[str, np.ndarray]:
        feeds = {IMAGE.name: np.stack(tensors), **stack_queries(queries)}
        fixed = self.model.batch_size
        if fixed is None or fixed == len(tensors):
            return self.model.run(feeds)
        # A graph exported with a fixed batch: run it in chunks, padding the last one by repetition.
        n, parts = len(tensors), []
        for start in range(0, n, fixed):
            idx = np.minimum(np.arange(start, start + fixed), n - 1)
            try:
                chunk = {k: v[idx] for k, v in feeds.items()}
            except MemoryError:                  # the model's fixed batch, not this input, asks for it
                raise ModelRunError(f"{self.model.path}: out of memory padding the inputs to the model's fixed batch "
                                    f"of {fixed}; export it with a smaller --batch, or a dynamic one") from None
            out = self.model.run(chunk)
            self.spec.check_arrays(out, fixed, str(self.model.path))     # before its rows are sliced off
            parts.append({k: v[:min(fixed, n - start)] for k, v in out.items()})
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def calibrate(self, image: np.ndarray | str | Path, segments: np.ndarray | None = None) -> Calibration:
        """Calibrate one image (uint8 BGR array or path); ``segments`` ``[N, 4]`` px skip the detector."""
        return self.calibrate_batch([image], None if segments is None else [segments])[0]

    def calibrate_batch(self, images: list, segments: list | None = None,
                        errors: str = "raise") -> list[Calibration | SofiEdgeError]:
        """Calibrate several images through one session call; ``segments``: one ``[N, 4]`` (or None) each.

        ``errors="return"`` keeps going past a bad input (unreadable file, no segments, too many
        pixels, out of memory): its slot holds the SofiEdgeError that says why, and the other images
        are still calibrated. A model that onnxruntime cannot run raises ModelRunError either way.
        """
        prepared = per_image(images, segments, errors, self._prepare)
        good = [p for p in prepared if not isinstance(p, SofiEdgeError)]
        if not good:
            return prepared
        outputs = self._run([p[0] for p in good], [p[2] for p in good])
        results, k = [], 0
        for p in prepared:
            if isinstance(p, SofiEdgeError):
                results.append(p)
                continue
            _, segs, _, backend, (w, h) = p
            try:
                cal = decode_outputs(
                    self.spec.arch, outputs, w, h, protocol=self.protocol, segments=segs, index=k,
                    semantics=self.spec.output_semantics or None, model_file=str(self.model.path),
                    lines_backend=backend)
            except OutputValueError as exc:             # this input's outputs only: the others are decoded
                if errors != "return":
                    raise
                results.append(exc)
            else:
                cal.engine = self.engine
                results.append(cal)
            k += 1
        return results

