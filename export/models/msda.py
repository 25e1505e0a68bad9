"""Multi-scale deformable attention (Deformable-DETR), pure PyTorch.

The sampling core is the grid_sample formulation (bilinear, zeros, align_corners=False),
which is what the official CUDA kernel computes. For ONNX it is emitted either
decomposed (GridSample per level) or as one ``sofi_edge::MSDeformAttn`` node with the
TensorRT/mmdeploy input layout; the choice is the module's ``core`` attribute.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from runtime.constants import MSDA_DOMAIN, MSDA_OP

from .bias_fold import linears

CORES = ("grid_sample", "custom")


def ms_deform_attn_core(value: torch.Tensor, spatial_shapes: list[tuple[int, int]],
                        sampling_locations: torch.Tensor, attention_weights: torch.Tensor) -> torch.Tensor:
    """Deformable sampling, summed with attention weights.

    value [N,S,M,D], sampling_locations [N,Lq,M,L,P,2] (x,y in [0,1]),
    attention_weights [N,Lq,M,L,P] → [N,Lq,M·D] (channel m·D+d).
    """
    n, _, m, d = value.shape
    _, lq, _, n_levels, n_points, _ = sampling_locations.shape
    value_list = value.split([h * w for h, w in spatial_shapes], dim=1)
    grids = 2 * sampling_locations - 1
    sampled = []
    for lvl, (h, w) in enumerate(spatial_shapes):
        value_l = value_list[lvl].flatten(2).transpose(1, 2).reshape(n * m, d, h, w)
        grid_l = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)          # [N·M, Lq, P, 2]
        sampled.append(F.grid_sample(value_l, grid_l, mode="bilinear",
                                     padding_mode="zeros", align_corners=False))
    weights = attention_weights.transpose(1, 2).reshape(n * m, 1, lq, n_levels * n_points)
    out = (torch.stack(sampled, dim=-2).flatten(-2) * weights).sum(-1)     # [N·M, D, Lq]
    return out.view(n, m * d, lq).transpose(1, 2).contiguous()


def ms_deform_attn_custom_node(value: torch.Tensor, spatial_shapes: list[tuple[int, int]],
                               sampling_locations: torch.Tensor, attention_weights: torch.Tensor) -> torch.Tensor:
    """The same computation as one ONNX node ``sofi_edge::MSDeformAttn`` (export only)."""
    n, _, m, d = value.shape
    lq = sampling_locations.shape[1]
    shapes = torch.tensor(spatial_shapes, dtype=torch.int64)
    sizes = [h * w for h, w in spatial_shapes]
    starts = torch.tensor([sum(sizes[:i]) for i in range(len(sizes))], dtype=torch.int64)
    return torch.onnx.ops.symbolic(
        f"{MSDA_DOMAIN}::{MSDA_OP}",
        (value, shapes, starts, sampling_locations, attention_weights),
        dtype=value.dtype, shape=(n, lq, m * d), version=1)


class MSDeformAttn(nn.Module):
    """Deformable attention over L levels with M heads and P points per head and level."""

    def __init__(self, d_model: int = 256, n_levels: int = 2, n_heads: int = 8, n_points: int = 4) -> None:
        super().__init__()
        self.d_model, self.n_levels, self.n_heads, self.n_points = d_model, n_levels, n_heads, n_points
        self.sampling_offsets = nn.Linear(d_model, n_heads * n_levels * n_points * 2)
        self.attention_weights = nn.Linear(d_model, n_heads * n_levels * n_points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self.core = "grid_sample"

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, input_flatten: torch.Tensor,
                spatial_shapes: list[tuple[int, int]]) -> torch.Tensor:
        """query [N,Lq,C], reference_points [N or 1,Lq,L,2] (x,y in [0,1]), input_flatten [N,S,C] → [N,Lq,C]."""
        n, lq, _ = query.shape
        m, n_levels, p = self.n_heads, self.n_levels, self.n_points
        value = self.value_proj(input_flatten).view(n, input_flatten.shape[1], m, self.d_model // m)
        # Offsets are in pixels of each level: x is divided by W_l, y by H_l. The division is folded into
        # the projection (a per-output-channel scale of its weight and bias, a constant in the graph), which
        # spares onnxruntime a slow 6-D broadcast Div; with power-of-two level sizes it is bit-identical.
        inv = torch.tensor([[1.0 / w, 1.0 / h] for h, w in spatial_shapes], dtype=query.dtype, device=query.device)
        scale = inv[None, :, None, :].expand(m, n_levels, p, 2).reshape(-1)
        offsets, weights = linears(query,
                                   (self.sampling_offsets.weight * scale[:, None], self.sampling_offsets.bias * scale),
                                   (self.attention_weights.weight, self.attention_weights.bias))
        offsets = offsets.view(n, lq, m, n_levels, p, 2)
        weights = weights.view(n, lq, m, n_levels * p).softmax(-1)
        weights = weights.view(n, lq, m, n_levels, p)
        # Repeating the reference over the points first makes the add broadcast over the heads only, a
        # contiguous L·P·2 run (onnxruntime's broadcasting is slow when the repeated run is 2 floats long).
        ref = reference_points[:, :, None, :, None, :].expand(-1, -1, -1, -1, p, -1)
        locations = ref + offsets
        if self.core == "custom" and torch.onnx.is_in_onnx_export():
            out = ms_deform_attn_custom_node(value, spatial_shapes, locations, weights)
        else:
            out = ms_deform_attn_core(value, spatial_shapes, locations, weights)
        return self.output_proj(out)
