"""The contract between exporter and runtime: what an exported model declares.

``ModelSpec`` is written into the ONNX ``metadata_props`` by the exporter
(``export.onnx_export``) and read back here by the runtime, so the runtime
configures itself from the model file alone, without torch.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from runtime import constants as C
from runtime.archs import (CAMERA_OUTPUTS, IMAGE, LINE_MASK, LINES, MAX_BATCH, OUTPUT_SEMANTICS, SEGS, aux_name,
                           head_tails)
import numpy as np

from runtime.errors import ModelLoadError, ModelMetadataError, ModelRunError
from runtime.pipeline.model_props import read_metadata_props
from runtime.pipeline.metadata_schema import PREFIX, SCHEMA_VERSION, parse_props  # noqa: F401 - PREFIX, SCHEMA_VERSION: read from here

# Element types that numpy holds exactly (numpy's names), which the engines hand out as arrays; and the
# head types the decoder reads (an export writes float32 heads; float16 where a graph was converted).
NUMPY_EXACT = frozenset({"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16",
                         "uint32", "uint64", "bool"})
HEAD_TYPES = ("float32", "float16")


@dataclass(frozen=True)
class ModelSpec:
    """Everything the runtime needs to know about an exported model."""

    arch: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    input_size: int = C.INPUT_SIZE
    mean: tuple[float, float, float] = C.IMAGENET_MEAN
    std: tuple[float, float, float] = C.IMAGENET_STD
    num_lines: int = C.NUM_LINES
    min_line_length: float = C.MIN_LINE_LENGTH
    samples_per_segment: int = C.SAMPLES_PER_SEGMENT
    msda: str = "none"                      # "grid_sample" | "custom" | "none" (no deformable attention)
    op_domain: str = C.MSDA_DOMAIN
    opset: int = C.DEFAULT_OPSET
    exporter_version: str = ""
    checkpoint_sha256: str = ""
    random_weights: bool = False
    aux_layers: int = 0                     # number of KEY_auxI outputs present
    output_semantics: dict[str, str] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    @property
    def needs_custom_op(self) -> bool:
        return self.msda == "custom"

    def to_props(self) -> dict[str, str]:
        """Flat ``{key: str}`` for ONNX ``metadata_props``."""
        out = {}
        for key, value in asdict(self).items():
            out[PREFIX + key] = value if isinstance(value, str) else json.dumps(value)
        return out

    @classmethod
    def from_props(cls, props: dict[str, str], source: str = "model") -> "ModelSpec":
        """Parse and validate ``metadata_props`` against ``SCHEMA``; raise ModelMetadataError naming the bad key."""
        ours = {k[len(PREFIX):]: v for k, v in props.items() if k.startswith(PREFIX)}
        if "arch" not in ours:
            raise ModelMetadataError(
                f"{source} has no sofi-edge metadata (no '{PREFIX}arch' key): it was not written by "
                "`sofi-edge export`. Export it with `sofi-edge export --arch ARCH --checkpoint CKPT --out MODEL.onnx`.")
        return cls(**parse_props(ours, source))

    def line_outputs(self) -> tuple[str, ...]:
        """Names of the line-logit outputs this spec's semantics decode."""
        sem = {**OUTPUT_SEMANTICS[self.arch], **self.output_semantics}
        return tuple(sem["line_logits"].split(","))

    def check_graph(self, inputs: list[str], outputs: list[str], source: str = "model") -> None:
        """Raise ModelLoadError unless the graph's ``inputs``/``outputs`` are what this spec declares.

        Every graph input must be one the runtime feeds and the spec lists, and every input the spec
        lists in the graph; every declared output, and every head the decoder reads (with its ``_auxI``
        copies), must be in the graph.
        """
        missing = [n for n in self.inputs if n not in inputs]
        if missing:
            raise ModelLoadError(f"{source}: metadata declares inputs {missing} the graph lacks; re-export the model.")
        unknown = [n for n in inputs if n not in self.inputs]
        if unknown:
            raise ModelLoadError(f"{source}: the graph has inputs {unknown} its metadata does not declare "
                                 f"({list(self.inputs)}); the file is not a consistent sofi-edge export.")
        needed = list(self.outputs) + [h for h in self.head_outputs() if h not in self.outputs]
        missing = [n for n in dict.fromkeys(needed) if n not in outputs]
        if missing:
            raise ModelLoadError(f"{source}: its {self.arch} metadata needs outputs {missing[:6]} that the graph "
                                 f"lacks (graph outputs: {outputs[:8]}); metadata and graph do not match: "
                                 "re-export the model.")

    def head_outputs(self) -> tuple[str, ...]:
        """Every output the decoder reads: the camera and line heads, then their ``_auxI`` copies."""
        heads = (*(t.name for t in CAMERA_OUTPUTS), *self.line_outputs())
        return heads + tuple(aux_name(h, i) for i in range(self.aux_layers) for h in heads)

    def check_output_types(self, types: dict[str, str], source: str = "model") -> None:
        """Raise ModelLoadError unless every graph output (``types``: name → element type, numpy's name
        where numpy has the type) is one numpy holds exactly, and every head the decoder reads is float32
        or float16, as an export writes them.

        onnxruntime cannot hand out bfloat16, float8 or int4 outputs at all (a RuntimeError per image), and
        OpenVINO hands out their raw bits as uint8 or float16, which the decoder read as a wrong camera; a
        float64 head runs at float32 on OpenVINO's CPU, so the two engines would disagree on it.
        """
        odd = {n: t for n, t in types.items() if t not in NUMPY_EXACT}
        if odd:
            shown = ", ".join(f"{n!r} is {t}" for n, t in list(odd.items())[:4])
            raise ModelLoadError(f"{source}: graph output(s) {shown}, a type the runtime cannot read; the file is "
                                 "malformed or was not written by `sofi-edge export`: re-export it.")
        wrong = {n: types[n] for n in self.head_outputs() if n in types and types[n] not in HEAD_TYPES}
        if wrong:
            shown = ", ".join(f"{n!r} is {t}" for n, t in list(wrong.items())[:4])
            raise ModelLoadError(f"{source}: head output(s) {shown}; the decoder reads {' or '.join(HEAD_TYPES)} "
                                 "heads, as `sofi-edge export` writes them: re-export the model.")

    def feed_shape(self, name: str) -> tuple[int, ...]:
        """The shape, after the batch axis, of what the runtime feeds input ``name``."""
        return {IMAGE.name: (3, self.input_size, self.input_size), LINES.name: (self.num_lines, 3),
                LINE_MASK.name: (self.num_lines, 1), SEGS.name: (self.num_lines, 4)}[name]

    def check_input_shapes(self, graph_inputs: dict[str, tuple[str, tuple | None]], source: str = "model") -> None:
        """Raise ModelLoadError unless each graph input takes what the runtime feeds it: float32, its rank,
        a batch axis that is dynamic or fixed to 1 … ``MAX_BATCH``, and fixed axes equal to the feed's.

        ``graph_inputs``: name → (element type as numpy names it, shape with None for a dynamic axis, or
        None when the graph declares no shape). Checked at load, so a mismatch stops the run (exit 2)
        instead of failing each input, and no fixed batch makes the runtime pad a call without bound.
        Every input's batch axis is the same: all dynamic, or all fixed to one size (onnxruntime refused
        a mixed graph at the first image, OpenVINO ran it).
        """
        batches: dict[str, int | None] = {}
        for name, (dtype, shape) in graph_inputs.items():
            want = self.feed_shape(name)
            fix = "the file is malformed or was not written by `sofi-edge export`: re-export it."
            if dtype != "float32":
                raise ModelLoadError(f"{source}: graph input {name!r} is {dtype}; the runtime feeds float32; {fix}")
            if shape is None or len(shape) != 1 + len(want):
                shown = "no declared shape" if shape is None else f"rank {len(shape)}"
                raise ModelLoadError(f"{source}: graph input {name!r} has {shown}; the runtime feeds "
                                     f"[batch, {', '.join(map(str, want))}]; {fix}")
            batch, rest = shape[0], shape[1:]
            batches[name] = batch
            if batch is not None and not 1 <= batch <= MAX_BATCH:
                raise ModelLoadError(f"{source}: graph input {name!r} has a fixed batch of {batch}; an export's is "
                                     f"1 to {MAX_BATCH}; {fix}")
            if any(got is not None and got != w for got, w in zip(rest, want)):
                shown = ", ".join("?" if d is None else str(d) for d in rest)
                raise ModelLoadError(f"{source}: graph input {name!r} takes [batch, {shown}]; its metadata makes the "
                                     f"runtime feed [batch, {', '.join(map(str, want))}]; {fix}")
        if len(set(batches.values())) > 1:
            shown = ", ".join(f"{n}: {'dynamic' if b is None else b}" for n, b in batches.items())
            raise ModelLoadError(f"{source}: its inputs' batch axes differ ({shown}); an export's are all dynamic "
                                 "or all fixed to one size: re-export it.")

    def check_arrays(self, outputs: dict, batch: int, source: str = "model") -> None:
        """Raise ModelRunError unless every output is an array ``[batch, ...]`` and every head the decoder
        reads has its shape.

        A graph can declare any output shape (or none): a wrong one would otherwise surface as a
        reshape error per image, or as line classes read from the wrong slots, and an extra output
        that is not batched (a scalar) as an IndexError where each input's row of it is kept.
        """
        for name, arr in outputs.items():
            shape = np.shape(arr) if isinstance(arr, np.ndarray) else None
            if shape is None or not shape or shape[0] != batch:
                shown = type(arr).__name__ if shape is None else str(list(shape))
                raise ModelRunError(f"{source}: output {name!r} is {shown}, not one row per input of the batch of "
                                    f"{batch}; the file is malformed or was not written by `sofi-edge export`: "
                                    "re-export it.")
        tails = head_tails(",".join(self.line_outputs()), self.num_lines)
        for layer in [""] + [aux_name("", i) for i in range(self.aux_layers)]:
            for head, tail in tails.items():
                arr = outputs.get(head + layer)
                want = (batch, *tail)
                if arr is None:
                    raise ModelRunError(f"{source}: the model gave no output {head + layer!r}; re-export it.")
                try:
                    arr = np.asarray(arr)
                except (ValueError, TypeError):            # e.g. a list of arrays of different shapes
                    raise ModelRunError(f"{source}: output {head + layer!r} is no array ({type(arr).__name__}); "
                                        "re-export the model.") from None
                kind = arr.dtype.kind
                if arr.shape != want or kind not in "fiu":
                    raise ModelRunError(f"{source}: output {head + layer!r} is {arr.dtype}{list(arr.shape)}, the "
                                        f"decoder needs a real-valued {list(want)}; the graph does not match its "
                                        "metadata: re-export the model.")


def read_props_raw(path: Path) -> dict[str, str]:
    """metadata_props straight from the file's protobuf (no session, no onnx package); refuses a repeated
    ``sofi_edge.*`` key as :func:`check_unique_keys` does."""
    entries = read_metadata_props(path)
    check_unique_keys(path, entries)
    for key, value in entries:
        if key is not None and key.startswith(PREFIX) and value is None:
            raise ModelMetadataError(f"{path}: metadata key {key!r} holds no UTF-8 text of at most 1 MiB; the file "
                                     "is malformed or was not written by `sofi-edge export`: re-export it.")
    return {k: v for k, v in entries if k is not None and v is not None}


def not_utf8_error(path: Path | str, exc: UnicodeDecodeError) -> ModelMetadataError:
    """The error for metadata text that is not UTF-8, which an engine's reader raised as ``exc``."""
    return ModelMetadataError(f"{path}: its metadata holds text that is not UTF-8 ({exc.reason} at byte "
                              f"{exc.start}); the file is malformed: re-export it.")


def not_utf8_names_error(path: Path | str, exc: UnicodeDecodeError) -> ModelLoadError:
    """The error for a graph input or output named in text that is not UTF-8 (an engine raised ``exc``)."""
    return ModelLoadError(f"{path}: the graph names an input or output in text that is not UTF-8 ({exc.reason} "
                          f"at byte {exc.start}); the file is malformed or was not written by `sofi-edge export`: "
                          "re-export it.")


def check_unique_keys(path: Path, entries: list[tuple[str | None, str | None]] | None = None) -> None:
    """Raise ModelMetadataError when the file repeats a ``sofi_edge.*`` key: onnxruntime reads the last of
    them and OpenVINO the first, so the two engines would configure themselves differently from one file."""
    seen: set[str] = set()
    for key, _ in read_metadata_props(path) if entries is None else entries:
        if key is not None and key.startswith(PREFIX):
            if key in seen:
                raise ModelMetadataError(
                    f"{path}: metadata key {key!r} appears more than once (onnxruntime reads the last, OpenVINO "
                    "the first); the file is malformed or was not written by `sofi-edge export`: re-export it.")
            seen.add(key)
