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

PREFIX = "sofi_edge."
SCHEMA_VERSION = 1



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
        """Parse ``metadata_props``; raise ModelMetadataError if they are not ours."""
        ours = {k[len(PREFIX):]: v for k, v in props.items() if k.startswith(PREFIX)}
        if "arch" not in ours:
            raise ModelMetadataError(
                f"{source} has no sofi-edge metadata (no '{PREFIX}arch' key): it was not written by "
                "`sofi-edge export`. Export it with `sofi-edge export --arch ARCH --checkpoint CKPT --out MODEL.onnx`.")
        kwargs = {}
        for name, f in cls.__dataclass_fields__.items():
            if name not in ours:
                continue
            raw = ours[name]
            kwargs[name] = raw if f.type == "str" else json.loads(raw)
        for name in ("inputs", "outputs", "mean", "std"):
            if name in kwargs:
                kwargs[name] = tuple(kwargs[name])
        try:
            spec = cls(**kwargs)
        except TypeError as exc:
            raise ModelMetadataError(f"{source}: incomplete sofi-edge metadata ({exc}); re-export the model.") from exc
        if spec.arch not in ARCHS:
            raise ModelMetadataError(f"{source}: unknown arch {spec.arch!r} in metadata; expected one of {ARCHS}.")
        if spec.schema_version > SCHEMA_VERSION:
            raise ModelMetadataError(
                f"{source} was exported by a newer sofi-edge (metadata schema {spec.schema_version} > "
                f"{SCHEMA_VERSION}); upgrade sofi-edge.")
        return spec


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
