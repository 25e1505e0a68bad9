"""Deformable-DETR encoder and decoder as SOFI configures them (post-norm, mask-free)."""
from __future__ import annotations

import torch
from torch import nn

from .attention import MultiheadAttention
from .bias_fold import linears
from .msda import MSDeformAttn


def ffn(x: torch.Tensor, linear1: nn.Linear, linear2: nn.Linear) -> torch.Tensor:
    """The post-norm layers' feed-forward branch (dropout is a no-op at inference)."""
    (hidden,) = linears(x, (linear1.weight, linear1.bias))
    return linear2(torch.relu(hidden))


class DeformableEncoderLayer(nn.Module):
    def __init__(self, d_model: int = 256, d_ffn: int = 2048, n_levels: int = 2, n_heads: int = 8,
                 n_points: int = 32) -> None:
        super().__init__()
        self.self_attn = MSDeformAttn(d_model, n_levels, n_heads, n_points)
        self.norm1 = nn.LayerNorm(d_model)
        self.linear1 = nn.Linear(d_model, d_ffn)
        self.linear2 = nn.Linear(d_ffn, d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, src: torch.Tensor, pos: torch.Tensor, reference_points: torch.Tensor,
                spatial_shapes: list[tuple[int, int]]) -> torch.Tensor:
        src = self.norm1(src + self.self_attn(src + pos, reference_points, src, spatial_shapes))
        return self.norm2(src + ffn(src, self.linear1, self.linear2))


class DeformableDecoderLayer(nn.Module):
    def __init__(self, d_model: int = 256, d_ffn: int = 2048, n_levels: int = 2, n_heads: int = 8,
                 n_points: int = 8) -> None:
        super().__init__()
        self.cross_attn = MSDeformAttn(d_model, n_levels, n_heads, n_points)
        self.norm1 = nn.LayerNorm(d_model)
        self.self_attn = MultiheadAttention(d_model, n_heads)
        self.norm2 = nn.LayerNorm(d_model)
        self.linear1 = nn.Linear(d_model, d_ffn)
        self.linear2 = nn.Linear(d_ffn, d_model)
        self.norm3 = nn.LayerNorm(d_model)

    def forward(self, tgt: torch.Tensor, query_pos: torch.Tensor, reference_points: torch.Tensor,
                memory: torch.Tensor, spatial_shapes: list[tuple[int, int]],
                tgt_padding_bias: torch.Tensor) -> torch.Tensor:
        q = tgt + query_pos
        tgt = self.norm2(tgt + self.self_attn(q, q, tgt, tgt_padding_bias))
        tgt = self.norm1(tgt + self.cross_attn(tgt + query_pos, reference_points, memory, spatial_shapes))
        return self.norm3(tgt + ffn(tgt, self.linear1, self.linear2))


class DeformableEncoder(nn.Module):
    def __init__(self, num_layers: int, **layer_kw) -> None:
        super().__init__()
        self.layers = nn.ModuleList([DeformableEncoderLayer(**layer_kw) for _ in range(num_layers)])

    def forward(self, src, pos, reference_points, spatial_shapes):
        for layer in self.layers:
            src = layer(src, pos, reference_points, spatial_shapes)
        return src


class DeformableDecoder(nn.Module):
    def __init__(self, num_layers: int, **layer_kw) -> None:
        super().__init__()
        self.layers = nn.ModuleList([DeformableDecoderLayer(**layer_kw) for _ in range(num_layers)])

    def forward(self, tgt, query_pos, reference_points, memory, spatial_shapes, tgt_padding_bias):
        """→ [num_layers, B, Q, C], every layer's output (no final norm)."""
        outs = []
        for layer in self.layers:
            tgt = layer(tgt, query_pos, reference_points, memory, spatial_shapes, tgt_padding_bias)
            outs.append(tgt)
        return torch.stack(outs)


def encoder_reference_points(spatial_shapes: list[tuple[int, int]]) -> torch.Tensor:
    """Pixel centres of every level, normalised, repeated for each level → [1, S, L, 2] (x, y).

    Valid ratios are all 1 (no padding at a fixed input size), so this is a constant.
    """
    points = []
    for h, w in spatial_shapes:
        ref_y, ref_x = torch.meshgrid(torch.linspace(0.5, h - 0.5, h, dtype=torch.float32),
                                      torch.linspace(0.5, w - 0.5, w, dtype=torch.float32), indexing="ij")
        points.append(torch.stack((ref_x.reshape(-1) / w, ref_y.reshape(-1) / h), -1))
    ref = torch.cat(points, 0)[None]
    return ref[:, :, None].expand(1, ref.shape[1], len(spatial_shapes), 2).contiguous()


class DeformableTransformer(nn.Module):
    """SOFI's transformer: ``level_embed``, encoder, decoder, ``reference_points`` (that key order)."""

    def __init__(self, d_model: int = 256, n_heads: int = 8, num_encoder_layers: int = 6,
                 num_decoder_layers: int = 6, d_ffn: int = 2048, n_levels: int = 2,
                 enc_n_points: int = 32, dec_n_points: int = 8) -> None:
        super().__init__()
        self.d_model = d_model
        self.level_embed = nn.Parameter(torch.zeros(n_levels, d_model))
        self.encoder = DeformableEncoder(num_encoder_layers, d_model=d_model, d_ffn=d_ffn, n_levels=n_levels,
                                         n_heads=n_heads, n_points=enc_n_points)
        self.decoder = DeformableDecoder(num_decoder_layers, d_model=d_model, d_ffn=d_ffn, n_levels=n_levels,
                                         n_heads=n_heads, n_points=dec_n_points)
        self.reference_points = nn.Linear(d_model, 2)

    def encode(self, srcs: list[torch.Tensor], pos: list[torch.Tensor],
               enc_reference: torch.Tensor) -> torch.Tensor:
        """srcs / pos: per level [B,C,H,W] / [1,C,H,W] → memory [B,S,C]."""
        shapes = [tuple(s.shape[-2:]) for s in srcs]
        src = torch.cat([s.flatten(2).transpose(1, 2) for s in srcs], 1)
        lvl_pos = torch.cat([p.flatten(2).transpose(1, 2) + self.level_embed[i][None, None]
                             for i, p in enumerate(pos)], 1)
        # The reference stays [1, S, L, 2] (broadcast over the batch): a constant the exported graph can fold.
        return self.encoder(src, lvl_pos, enc_reference, shapes)

    def decode(self, memory: torch.Tensor, shapes: list[tuple[int, int]], query_embed: torch.Tensor,
               l_geo: torch.Tensor, l_con: torch.Tensor, tgt_padding_bias: torch.Tensor) -> torch.Tensor:
        """Camera queries from ``query_embed`` [3, 2C] + line queries → hs [layers, B, 3+N, C]."""
        b = memory.shape[0]
        cam_pos, cam_tgt = query_embed.split(self.d_model, dim=1)
        query_pos = torch.cat([cam_pos[None].expand(b, -1, -1), l_geo], 1)
        tgt = torch.cat([cam_tgt[None].expand(b, -1, -1), l_con], 1)
        ref = self.reference_points(query_pos).sigmoid()
        ref = ref[:, :, None].expand(-1, -1, len(shapes), -1)               # valid ratios are 1
        return self.decoder(tgt, query_pos, ref, memory, shapes, tgt_padding_bias)
