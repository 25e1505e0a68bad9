"""Prediction heads and the output dicts of the official models."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from runtime.archs import FOVY, HL, VERTICAL_HORIZONTAL_LINES, ZVP, TensorSpec


def shared_linear(in_features: int, out_features: int, times: int) -> nn.ModuleList:
    """One Linear registered ``times`` times, as SOFI does (keys ``name.{0..5}.*``, one parameter)."""
    lin = nn.Linear(in_features, out_features)
    return nn.ModuleList([lin] * times)


def split_layers(per_layer: dict[str, torch.Tensor], aux: bool) -> dict:
    """{key: [layers, …]} → the official dict: final layer's keys, plus ``aux_outputs`` (layers 0..L−2)."""
    out = {k: v[-1] for k, v in per_layer.items()}
    if aux:
        n = next(iter(per_layer.values())).shape[0]
        out["aux_outputs"] = [{k: v[i] for k, v in per_layer.items()} for i in range(n - 1)]
    return out


# CTRL-C / MSCC heads as (attribute, the output it makes), in the official registration order (= state-dict
# key order); each Linear's width is its output's last axis.
CTRLC_HEADS: tuple[tuple[str, TensorSpec], ...] = (("zvp_embed", ZVP), ("fovy_embed", FOVY), ("hl_embed", HL),
                                                    ("vline_class_embed", VERTICAL_HORIZONTAL_LINES[0]),
                                                    ("hline_class_embed", VERTICAL_HORIZONTAL_LINES[1]))


def add_ctrlc_heads(module: nn.Module, hidden_dim: int) -> None:
    """Register the five CTRL-C / MSCC prediction heads on ``module`` (official names and order)."""
    for name, output in CTRLC_HEADS:
        setattr(module, name, nn.Linear(hidden_dim, output.shape[-1]))


def ctrlc_heads(hs: torch.Tensor, module: nn.Module) -> dict[str, torch.Tensor]:
    """CTRL-C / MSCC heads of ``module`` on hs [layers,B,Q,C]: unit zvp and hl, fovy = sigmoid·π (radians)."""
    vline, hline = VERTICAL_HORIZONTAL_LINES
    return {
        ZVP.name: F.normalize(module.zvp_embed(hs[:, :, 0]), p=2, dim=-1),
        FOVY.name: module.fovy_embed(hs[:, :, 1]).sigmoid() * torch.pi,
        HL.name: F.normalize(module.hl_embed(hs[:, :, 2]), p=2, dim=-1),
        vline.name: module.vline_class_embed(hs[:, :, 3:]),
        hline.name: module.hline_class_embed(hs[:, :, 3:]),
    }
