"""Linear layers whose bias rides inside the matrix product, in the exported graph only.

Why: onnxruntime runs a 3-D MatMul and its bias Add as two kernels, the Add one more
pass over the output — [B, 5120, 2048] after SOFI's feed-forward expansion. With a
column of ones appended to the input and the bias as the weight's last column, the
GEMM accumulates the bias itself; the extra column costs a pass over the input, which is
narrower than the output wherever this is used. Eager PyTorch keeps ``F.linear``, whose
addmm already fuses the bias.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def linears(x: torch.Tensor, *weight_bias: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """``F.linear(x, w, b)`` for each (w, b) pair; when exporting, one ones column serves them all."""
    if not torch.onnx.is_in_onnx_export():
        return tuple(F.linear(x, w, b) for w, b in weight_bias)
    x1 = torch.cat([x, torch.ones_like(x[..., :1])], -1)
    return tuple(F.linear(x1, torch.cat([w, b[:, None]], 1)) for w, b in weight_bias)
