"""``build_model``: the official configuration of each architecture as a PyTorch module."""
from __future__ import annotations

from torch import nn

from runtime.archs import get_arch

from .models.ctrlc import CTRLC
from .models.mscc import MSCC
from .models.sofi import SOFI

_CLASSES = {"sofi": SOFI, "ctrlc": CTRLC, "mscc": MSCC}


def build_model(arch: str) -> nn.Module:
    """The architecture ``arch`` (``sofi``, ``ctrlc``, ``mscc``) with the official configuration, in eval mode."""
    get_arch(arch)
    model = _CLASSES[arch]()
    model.arch = arch
    return model.eval()
