"""Constants shared by the exporter and the runtime.

The exporter writes these into every ONNX model's metadata; the runtime reads
them back from the model (``runtime.pipeline.metadata``), so a model is self-describing.
They are defined once, here, because this module is importable without torch.
"""
from __future__ import annotations

INPUT_SIZE: int = 512                      # network input is INPUT_SIZE x INPUT_SIZE
IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)
NUM_LINES: int = 512                       # line-query slots
MIN_LINE_LENGTH: float = 10.0              # px, strict ">" as in the official loaders
SAMPLES_PER_SEGMENT: int = 16              # SOFI's points sampled along each segment
DEFAULT_OPSET: int = 18
MAX_IMAGE_PIXELS: int = 100_000_000         # inputs above this are refused before decoding

# Defined with their kernels (custom_ops imports nothing of the project), re-exported here so
# the runtime and the exporter read every shared constant from one module.
from custom_ops.lsd.defaults import (LSD_ANG_TH, LSD_DENSITY_TH, LSD_EPS, LSD_MAX_GRAD,  # noqa: E402,F401
                                     LSD_N_BINS, LSD_QUANT, LSD_SCALE, LSD_SIGMA_SCALE)
from custom_ops.msda.constants import DOMAIN as MSDA_DOMAIN, OP as MSDA_OP  # noqa: E402,F401
