"""The contract between exporter and runtime: what an exported model declares.

``ModelSpec`` is written into the ONNX ``metadata_props`` by the exporter
(``export.onnx_export``) and read back here by the runtime, so the runtime
configures itself from the model file alone, without torch.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from custom_ops.paths import BUILD_COMMAND
from runtime import constants as C
from runtime.archs import ARCHS, OUTPUT_SEMANTICS  # noqa: F401 - OUTPUT_SEMANTICS: declared per arch there
from runtime.errors import ModelMetadataError
from runtime.pipeline.metadata_schema import PREFIX, SCHEMA_VERSION, parse_props  # noqa: F401 - PREFIX, SCHEMA_VERSION: read from here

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

        Every graph input must be one the runtime feeds and the spec lists; every declared
        output, and every head the decoder reads (with its ``_auxI`` copies), must be in the graph.
        """
        from runtime.errors import ModelLoadError

        unknown = [n for n in inputs if n not in self.inputs]
        if unknown:
            raise ModelLoadError(f"{source}: the graph has inputs {unknown} its metadata does not declare "
                                 f"({list(self.inputs)}); the file is not a consistent sofi-edge export.")
        heads = ("pred_zvp", "pred_fovy", "pred_hl", *self.line_outputs())
        needed = list(self.outputs) + [h for h in heads if h not in self.outputs]
        needed += [f"{h}_aux{i}" for i in range(self.aux_layers) for h in heads]
        missing = [n for n in dict.fromkeys(needed) if n not in outputs]
        if missing:
            raise ModelLoadError(f"{source}: its {self.arch} metadata needs outputs {missing[:6]} that the graph "
                                 f"lacks (graph outputs: {outputs[:8]}); metadata and graph do not match: "
                                 "re-export the model.")


    def check_arrays(self, outputs: dict, batch: int, source: str = "model") -> None:
        """Raise ModelRunError unless every head the decoder reads has its shape ``[batch, ...]``.

        A graph can declare any output shape (or none): a wrong one would otherwise surface as a
        reshape error per image, or as line classes read from the wrong slots.
        """
        import numpy as np

        from runtime.errors import ModelRunError

        tails = {"pred_zvp": (3,), "pred_fovy": (1,), "pred_hl": (3,)}
        for name in self.line_outputs():
            tails[name] = (self.num_lines, 3 if name == "pred_line_class_logits" else 1)
        for layer in [""] + [f"_aux{i}" for i in range(self.aux_layers)]:
            for head, tail in tails.items():
                arr = outputs.get(head + layer)
                want = (batch, *tail)
                if arr is None:
                    raise ModelRunError(f"{source}: the model gave no output {head + layer!r}; re-export it.")
                arr = np.asarray(arr)
                kind = arr.dtype.kind
                if arr.shape != want or kind not in "fiu":
                    raise ModelRunError(f"{source}: output {head + layer!r} is {arr.dtype}{list(arr.shape)}, the "
                                        f"decoder needs a real-valued {list(want)}; the graph does not match its "
                                        "metadata: re-export the model.")


def read_props_raw(path: Path) -> dict[str, str]:
    """metadata_props straight from the protobuf, via the onnx package if present."""
    try:
        import onnx
    except ImportError as exc:  # pragma: no cover - runtime-only installs
        raise ModelMetadataError(
            f"cannot read metadata of {path} without loading it; install the custom-op library "
            f"({BUILD_COMMAND}) or the onnx package.") from exc
    model = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}
