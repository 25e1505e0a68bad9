"""One declared config per architecture: model class, inputs, outputs, output semantics.

Read by ``build_model``, the checkpoint loader and the exporter; the exporter writes
the relevant part into the ONNX metadata (``runtime.pipeline.metadata.ModelSpec``).
"""
from __future__ import annotations

from dataclasses import dataclass

from runtime.pipeline.metadata import OUTPUT_SEMANTICS


@dataclass(frozen=True)
class ArchConfig:
    name: str
    display: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    has_msda: bool
    num_aux: int = 5

    @property
    def semantics(self) -> dict[str, str]:
        return OUTPUT_SEMANTICS[self.name]


CAMERA_OUTPUTS = ("pred_zvp", "pred_fovy", "pred_hl")

ARCH_CONFIGS: dict[str, ArchConfig] = {
    "sofi": ArchConfig("sofi", "SOFI", ("image", "lines", "line_mask", "segs"),
                       CAMERA_OUTPUTS + ("pred_line_score_logits", "pred_line_class_logits"), has_msda=True),
    "ctrlc": ArchConfig("ctrlc", "CTRL-C", ("image", "lines", "line_mask"),
                        CAMERA_OUTPUTS + ("pred_vline_logits", "pred_hline_logits"), has_msda=False),
    "mscc": ArchConfig("mscc", "MSCC", ("image", "lines", "line_mask"),
                       CAMERA_OUTPUTS + ("pred_vline_logits", "pred_hline_logits"), has_msda=False),
}


def get_arch(name: str) -> ArchConfig:
    try:
        return ARCH_CONFIGS[name]
    except KeyError:
        raise ValueError(f"unknown arch {name!r}; choose one of {', '.join(ARCH_CONFIGS)}") from None
