"""ResNet-50 v1.5 with frozen batch norm, keyed like torchvision's ``resnet50``.

The official models wrap it as ``backbone.0.body.*`` (DETR's Joiner/IntermediateLayerGetter);
``Backbone`` reproduces that prefix so state dicts load unchanged.
"""
from __future__ import annotations

import torch
from torch import nn


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm with fixed statistics: ``y = x·s + (β − μ·s)``, ``s = γ/√(σ²+1e-5)``.

    Buffers only (weight, bias, running_mean, running_var) and no num_batches_tracked,
    exactly the official checkpoint layout.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # torchvision / nn.BatchNorm2d checkpoints carry this counter; it means nothing here (checkpoint.py's
        # strict pre-check drops it too).
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


class Bottleneck(nn.Module):
    """torchvision v1.5 bottleneck: the stride sits on the 3×3 conv."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        width = planes
        out = planes * self.expansion
        self.conv1 = nn.Conv2d(inplanes, width, 1, bias=False)
        self.bn1 = FrozenBatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = FrozenBatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out, 1, bias=False)
        self.bn3 = FrozenBatchNorm2d(out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != out:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, out, 1, stride=stride, bias=False), FrozenBatchNorm2d(out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + identity)


STAGE_BLOCKS = {"layer1": 3, "layer2": 4, "layer3": 6, "layer4": 3}
STAGE_CHANNELS = {"layer1": 256, "layer2": 512, "layer3": 1024, "layer4": 2048}


class ResNet50Body(nn.Module):
    """Stem and stages up to ``last_stage``; returns the requested stages' maps."""

    def __init__(self, return_stages: tuple[str, ...]) -> None:
        super().__init__()
        self.return_stages = tuple(return_stages)
        last = max(int(s[-1]) for s in return_stages)
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = FrozenBatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes = 64
        for i in range(1, last + 1):
            name = f"layer{i}"
            planes = 64 * 2 ** (i - 1)
            blocks = [Bottleneck(inplanes, planes, stride=1 if i == 1 else 2)]
            inplanes = planes * Bottleneck.expansion
            blocks += [Bottleneck(inplanes, planes) for _ in range(STAGE_BLOCKS[name] - 1)]
            self.add_module(name, nn.Sequential(*blocks))
        self.num_stages = last

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        out = []
        for i in range(1, self.num_stages + 1):
            x = getattr(self, f"layer{i}")(x)
            if f"layer{i}" in self.return_stages:
                out.append(x)
        return out


class BackboneBase(nn.Module):
    """Holds ``body`` so keys read ``…0.body.layer1.0.conv1.weight``."""

    def __init__(self, return_stages: tuple[str, ...]) -> None:
        super().__init__()
        self.body = ResNet50Body(return_stages)


class Backbone(nn.ModuleList):
    """``backbone.0.body.*`` keys; index 1 (the sine encoding) has no parameters."""

    def __init__(self, return_stages: tuple[str, ...]) -> None:
        super().__init__([BackboneBase(return_stages)])
        self.num_channels = [STAGE_CHANNELS[s] for s in return_stages]

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """``image`` [B,3,H,W] → the requested stages, shallow to deep."""
        return self[0].body(image)
