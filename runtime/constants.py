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
MSDA_DOMAIN: str = "sofi_edge"
MSDA_OP: str = "MSDeformAttn"
ARCHS: tuple[str, ...] = ("sofi", "ctrlc", "mscc")
MAX_IMAGE_PIXELS: int = 100_000_000         # inputs above this are refused before decoding

# pylsd-nova defaults used at training time: lsd(gray, scale=0.5)
LSD_SCALE: float = 0.5
LSD_SIGMA_SCALE: float = 0.6
LSD_ANG_TH: float = 22.5
LSD_QUANT: float = 2.0
LSD_EPS: float = 0.0
LSD_DENSITY_TH: float = 0.7
LSD_N_BINS: int = 1024
LSD_MAX_GRAD: float = 255.0                # gradient norm of pylsd's top pseudo-ordering bin
