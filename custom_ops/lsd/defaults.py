"""LSD's parameters as pylsd-nova uses them at training time: ``lsd(gray, scale=0.5)``."""
from __future__ import annotations

LSD_SCALE: float = 0.5
LSD_SIGMA_SCALE: float = 0.6
LSD_ANG_TH: float = 22.5
LSD_QUANT: float = 2.0
LSD_EPS: float = 0.0
LSD_DENSITY_TH: float = 0.7
LSD_N_BINS: int = 1024
LSD_MAX_GRAD: float = 255.0                # gradient norm of pylsd's top pseudo-ordering bin
