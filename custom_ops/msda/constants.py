"""The custom op's name: the domain and op type the kernel registers and the exporter emits."""
from __future__ import annotations

DOMAIN: str = "sofi_edge"
OP: str = "MSDeformAttn"
OP_VERSION: int = 1                 # the opset version of DOMAIN the kernel registers
