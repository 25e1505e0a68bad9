"""MSCC as in SOFI's code: CTRL-C on layer4 (coarse), then a DETR stage on layer3 (fine).

The fine decoder's positional queries are the coarse decoder's last states for all
3+N queries, with zero content; only the fine heads produce outputs.
"""
from __future__ import annotations

import torch
from torch import nn

from runtime.archs import TransformerDims, get_arch
from runtime.constants import INPUT_SIZE

from .ctrlc import CTRLC, line_padding_bias
from .detr import DetrTransformer
from .heads import add_ctrlc_heads, ctrlc_heads, split_layers
from .position import sine_position_encoding


class MSCC(nn.Module):
    """forward(image [B,3,512,512], lines [B,N,3], line_mask [B,N,1]) → official dict."""

    def __init__(self, dims: TransformerDims = get_arch("mscc").dims, input_size: int = INPUT_SIZE) -> None:
        super().__init__()
        hidden_dim = dims.hidden
        # The coarse stage is a CTRL-C of the same sizes, with SOFI's half-pixel sine encoding.
        self.ctrlc = CTRLC(dims, input_size, half_pixel_pos=True, return_stages=("layer3", "layer4"))
        self.backbone = self.ctrlc.backbone          # registered twice, as in the official module
        self.transformer = DetrTransformer(hidden_dim, dims.heads, dims.layers, dims.layers, dims.ffn)
        add_ctrlc_heads(self, hidden_dim)
        self.input_proj = nn.Conv2d(1024, hidden_dim, 1)
        side = input_size // 16
        self.register_buffer("pos_c4", sine_position_encoding(side, side, hidden_dim // 2, half_pixel=True),
                             persistent=False)

    def forward(self, image: torch.Tensor, lines: torch.Tensor, line_mask: torch.Tensor, aux: bool = False) -> dict:
        c4, c5 = self.backbone(image)
        coarse = self.ctrlc.decoder_states(c5, lines, line_mask)[-1]      # [B, 3+N, C]
        hs, _ = self.transformer(self.input_proj(c4), self.pos_c4, coarse, torch.zeros_like(coarse),
                                 line_padding_bias(line_mask))
        heads = ctrlc_heads(hs, self)
        return split_layers(heads, aux)
