"""Access to tests/fixtures/official (the official code's outputs, copied from ../shared/fixtures/official): cases, weights made by weights_rule.py, official-format files."""
from __future__ import annotations

import importlib.util
import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from runtime.archs import ARCHS, aux_name, get_arch  # noqa: F401 - ARCHS: the archs the fixtures cover

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "official"  # a copy of ../shared/fixtures/official
CASES = ("street", "mosaic")


@lru_cache(maxsize=None)
def weights_rule():
    spec = importlib.util.spec_from_file_location("weights_rule", FIXTURES / "weights_rule.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@lru_cache(maxsize=None)
def key_spec(arch: str) -> list[dict]:
    return json.loads((FIXTURES / f"{arch}.spec.json").read_text())


def load_case(arch: str, case: str) -> dict[str, np.ndarray]:
    with np.load(FIXTURES / f"{arch}.{case}.npz") as data:
        return {k: data[k] for k in data.files}


def state_dict(arch: str, seed: int) -> dict[str, np.ndarray]:
    return weights_rule().make_state_dict(key_spec(arch), seed)


def save_official_checkpoint(arch: str, seed: int, path: Path, **extra) -> Path:
    """Write the weights as the official training code saves them: ``{'model': state_dict, …}``."""
    import torch

    sd = state_dict(arch, seed)
    torch.save({"model": {k: torch.from_numpy(v) for k, v in sd.items()}, **extra}, path)
    return path


def model_inputs(arch: str, case: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The network inputs of a case, named as the exported graph names them."""
    return {k: case[f"input_{k}"] for k in get_arch(arch).input_names}


def expected_outputs(case: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``out.KEY`` → KEY and ``out.auxI.KEY`` → KEY_auxI, the exported output names."""
    out = {}
    for k, v in case.items():
        if not k.startswith("out."):
            continue
        parts = k.split(".")
        out[parts[1] if len(parts) == 2 else aux_name(parts[2], int(parts[1].removeprefix("aux")))] = v
    return out
