"""CTRL-C: a DETR transformer on layer4 with line queries carrying geometry as content."""
from __future__ import annotations

import torch
from torch import nn

from runtime.archs import TransformerDims, get_arch
from runtime.constants import INPUT_SIZE

from .attention import key_padding_bias
from .backbone import Backbone
from .detr import DetrTransformer
from .heads import add_ctrlc_heads, ctrlc_heads, split_layers
from .lines import structure_tensor
from .position import sine_position_encoding


def line_padding_bias(line_mask: torch.Tensor, num_camera_queries: int = 3) -> torch.Tensor:
    """line_mask [B,N,1] (1 = real) → additive key mask [B,3+N] for the decoder's self-attention."""
    padded = line_mask.squeeze(2) < 0.5
    return key_padding_bias(torch.cat([torch.zeros_like(padded[:, :num_camera_queries]), padded], 1))


class CTRLC(nn.Module):
    """forward(image [B,3,512,512], lines [B,N,3], line_mask [B,N,1]) → official dict.

    ``half_pixel_pos`` selects the sine-encoding variant: False for the official
    CTRL-C (jwlee-vcl), True for SOFI's copy of it (the coarse stage of MSCC).
    ``return_stages`` lets MSCC take layer3 from the same backbone.
    """

    def __init__(self, dims: TransformerDims = get_arch("ctrlc").dims, input_size: int = INPUT_SIZE,
                 half_pixel_pos: bool = False, return_stages: tuple[str, ...] = ("layer4",)) -> None:
        super().__init__()
        hidden_dim = dims.hidden
        self.transformer = DetrTransformer(hidden_dim, dims.heads, dims.layers, dims.layers, dims.ffn)
        add_ctrlc_heads(self, hidden_dim)
        self.input_proj = nn.Conv2d(2048, hidden_dim, 1)
        self.query_embed = nn.Embedding(3, hidden_dim)
        self.input_line_proj = nn.Linear(6, hidden_dim)
        self.backbone = Backbone(return_stages)
        side = input_size // 32
        self.register_buffer("pos_c5", sine_position_encoding(side, side, hidden_dim // 2, half_pixel=half_pixel_pos),
                             persistent=False)

    def decoder_states(self, c5: torch.Tensor, lines: torch.Tensor, line_mask: torch.Tensor) -> torch.Tensor:
        """Layer4 map [B,2048,16,16] + lines → hs [layers, B, 3+N, C]."""
        b = c5.shape[0]
        line_tokens = self.input_line_proj(structure_tensor(lines))
        cam = self.query_embed.weight[None].expand(b, -1, -1)
        query_pos = torch.cat([cam, torch.zeros_like(line_tokens)], 1)
        tgt = torch.cat([torch.zeros_like(cam), line_tokens], 1)
        hs, _ = self.transformer(self.input_proj(c5), self.pos_c5, query_pos, tgt, line_padding_bias(line_mask))
        return hs

    def forward(self, image: torch.Tensor, lines: torch.Tensor, line_mask: torch.Tensor, aux: bool = False) -> dict:
        hs = self.decoder_states(self.backbone(image)[-1], lines, line_mask)
        heads = ctrlc_heads(hs, self)
        return split_layers(heads, aux)
