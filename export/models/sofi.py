"""SOFI: deformable transformer over layer2+layer3 with mixed (geometric + sampled) line queries."""
from __future__ import annotations

import torch
from torch import nn

from runtime.archs import FOVY, HL, SCORE_CLASS_LINES, ZVP, TransformerDims, get_arch
from runtime.constants import INPUT_SIZE, NUM_LINES, SAMPLES_PER_SEGMENT

from .attention import key_padding_bias
from .backbone import Backbone
from .deformable import DeformableTransformer, encoder_reference_points
from .heads import shared_linear, split_layers
from .lines import line_content, sample_line_features, segment_sample_grid, structure_tensor
from .position import sine_position_encoding

STAGES = ("layer2", "layer3")
STRIDES = (8, 16)


class SOFI(nn.Module):
    """forward(image [B,3,512,512], lines [B,N,3], line_mask [B,N,1], segs [B,N,4]) → official dict."""

    def __init__(self, dims: TransformerDims = get_arch("sofi").dims, input_size: int = INPUT_SIZE,
                 samples_per_segment: int = SAMPLES_PER_SEGMENT) -> None:
        super().__init__()
        hidden_dim, layers, levels = dims.hidden, dims.layers, len(STAGES)
        score, cls = SCORE_CLASS_LINES
        self.samples_per_segment = samples_per_segment
        self.transformer = DeformableTransformer(hidden_dim, dims.heads, layers, layers, dims.ffn, levels,
                                                 dims.enc_points, dims.dec_points)
        self.zvp_embed = shared_linear(hidden_dim, ZVP.shape[-1], layers)
        self.fovy_embed = shared_linear(hidden_dim, FOVY.shape[-1], layers)
        self.hl_embed = shared_linear(hidden_dim, HL.shape[-1], layers)
        self.line_class_embed = shared_linear(hidden_dim, cls.shape[-1], layers)
        self.line_score_embed = shared_linear(hidden_dim, score.shape[-1], layers)
        self.input_line_geometric_proj = nn.Linear(6, hidden_dim)
        self.line_features_proj = nn.Conv2d(levels * samples_per_segment, 1, 1, bias=False)
        self.query_embed = nn.Embedding(3, hidden_dim * 2)
        self.input_proj = nn.ModuleList([
            nn.Sequential(nn.Conv2d(c, hidden_dim, 1), nn.GroupNorm(hidden_dim // dims.heads, hidden_dim))
            for c in (512, 1024)])
        self.backbone = Backbone(STAGES)
        self.spatial_shapes = [(input_size // s, input_size // s) for s in STRIDES]
        for i, (h, w) in enumerate(self.spatial_shapes):
            self.register_buffer(f"pos_{i}", sine_position_encoding(h, w, hidden_dim // 2), persistent=False)
        self.register_buffer("enc_reference", encoder_reference_points(self.spatial_shapes), persistent=False)

    def forward(self, image: torch.Tensor, lines: torch.Tensor, line_mask: torch.Tensor, segs: torch.Tensor,
                aux: bool = False) -> dict:
        feats = self.backbone(image)
        srcs = [proj(f) for proj, f in zip(self.input_proj, feats)]
        padded = line_mask.squeeze(2) < 0.5
        l_geo = self.input_line_geometric_proj(structure_tensor(lines))
        grid = segment_sample_grid(segs, self.samples_per_segment)
        if torch.onnx.is_in_onnx_export():
            l_con = line_content(srcs, grid, self.line_features_proj.weight)
        else:                     # eager keeps the official module call (its output is a checked intermediate)
            l_con = self.line_features_proj(sample_line_features(srcs, grid)).squeeze(1)
        pos = [getattr(self, f"pos_{i}") for i in range(len(srcs))]
        memory = self.transformer.encode(srcs, pos, self.enc_reference)
        cam_pad = torch.zeros_like(padded[:, :3])
        bias = key_padding_bias(torch.cat([cam_pad, padded], 1))
        hs = self.transformer.decode(memory, self.spatial_shapes, self.query_embed.weight, l_geo, l_con, bias)
        score, cls = SCORE_CLASS_LINES
        per_layer = {
            ZVP.name: torch.stack([h(x[:, 0]) for h, x in zip(self.zvp_embed, hs)]),
            FOVY.name: torch.stack([h(x[:, 1]) for h, x in zip(self.fovy_embed, hs)]),
            HL.name: torch.stack([h(x[:, 2]) for h, x in zip(self.hl_embed, hs)]),
            score.name: torch.stack([h(x[:, 3:]) for h, x in zip(self.line_score_embed, hs)]),
            cls.name: torch.stack([h(x[:, 3:]) for h, x in zip(self.line_class_embed, hs)]),
        }
        return split_layers(per_layer, aux)
