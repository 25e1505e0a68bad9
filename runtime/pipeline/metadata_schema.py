"""The one declared schema of a model's ``sofi_edge.*`` metadata, and its validating parser.

A model file may come from anywhere, so every key is checked at load for its JSON
syntax, type, length and range before the runtime acts on it (``num_lines`` sizes
arrays, ``input_size`` sizes a resize, ``mean``/``std`` broadcast against the image).
A bad key raises ModelMetadataError with one line naming the key; keys this
version does not know are ignored, and a newer schema version is refused.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from runtime.archs import ARCHS, GRAPH_INPUTS as _INPUT_SPECS, SEMANTICS_CHOICES
from runtime.errors import ModelMetadataError

PREFIX = "sofi_edge."
SCHEMA_VERSION = 1
MAX_RAW_CHARS = 65536            # no real value comes near; bounds the JSON parse of a crafted file
MSDA_MODES: tuple[str, ...] = ("grid_sample", "custom", "none")
GRAPH_INPUTS: tuple[str, ...] = tuple(t.name for t in _INPUT_SPECS)   # what the runtime feeds


class _Bad(Exception):
    """A value that breaks its key's rule; the text says which rule."""


@dataclass(frozen=True)
class Key:
    """One metadata key: whether it is JSON (else a plain string) and the check its value must pass."""

    json: bool
    check: Callable[[Any], Any]
    required: bool = False


def _int(lo: int, hi: int) -> Callable[[Any], int]:
    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _Bad(f"must be an integer in [{lo}, {hi}]")
        if not lo <= v <= hi:
            raise _Bad(f"must be in [{lo}, {hi}]")
        return v
    return check


def _float(lo: float, hi: float, *, open_lo: bool = False) -> Callable[[Any], float]:
    left = "(" if open_lo else "["

    def check(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _Bad(f"must be a finite number in {left}{lo:g}, {hi:g}]")
        if not ((lo < v) if open_lo else (lo <= v)) or v > hi:
            raise _Bad(f"must be in {left}{lo:g}, {hi:g}]")
        return float(v)
    return check


def _triple(item: Callable[[Any], float]) -> Callable[[Any], tuple[float, float, float]]:
    def check(v: Any) -> tuple[float, float, float]:
        if not isinstance(v, list) or len(v) != 3:
            raise _Bad("must be a list of 3 numbers (one per RGB channel)")
        return tuple(item(x) for x in v)  # type: ignore[return-value]
    return check


def _names(allowed: tuple[str, ...] | None, max_len: int) -> Callable[[Any], tuple[str, ...]]:
    def check(v: Any) -> tuple[str, ...]:
        if not isinstance(v, list) or not 1 <= len(v) <= max_len:
            raise _Bad(f"must be a list of 1 to {max_len} names")
        if not all(isinstance(x, str) and 0 < len(x) <= 256 for x in v) or len(set(v)) != len(v):
            raise _Bad("must hold distinct non-empty strings")
        if allowed is not None and any(x not in allowed for x in v):
            raise _Bad(f"may only name {list(allowed)}")
        return tuple(v)
    return check


def _choice(options: tuple[str, ...]) -> Callable[[Any], str]:
    def check(v: Any) -> str:
        if v not in options:
            raise _Bad(f"must be one of {list(options)}")
        return v
    return check


def _text(max_len: int, charset: str | None = None) -> Callable[[Any], str]:
    def check(v: Any) -> str:
        if len(v) > max_len or (charset is not None and any(c not in charset for c in v)):
            raise _Bad(f"must be at most {max_len} characters" + (f" of {charset!r}" if charset else ""))
        return v
    return check


def _bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise _Bad("must be true or false")
    return v


def _semantics(v: Any) -> dict[str, str]:
    if not isinstance(v, dict):
        raise _Bad(f"must be an object with keys among {list(SEMANTICS_CHOICES)}")
    for key, value in v.items():
        if key not in SEMANTICS_CHOICES:
            raise _Bad(f"has unknown key {key!r}; known: {list(SEMANTICS_CHOICES)}")
        if value not in SEMANTICS_CHOICES[key]:
            raise _Bad(f"[{key!r}] must be one of {list(SEMANTICS_CHOICES[key])}")
    return dict(v)


def _sha256(v: str) -> str:
    if v and (len(v) != 64 or any(c not in "0123456789abcdef" for c in v)):
        raise _Bad("must be empty or 64 lowercase hex digits")
    return v


# The declared schema: every field of ModelSpec, its encoding and its rule.
SCHEMA: dict[str, Key] = {
    "arch": Key(False, _choice(ARCHS), required=True),
    "inputs": Key(True, _names(GRAPH_INPUTS, len(GRAPH_INPUTS)), required=True),
    "outputs": Key(True, _names(None, 1024), required=True),
    "input_size": Key(True, _int(32, 4096)),
    "mean": Key(True, _triple(_float(-10.0, 10.0))),
    # std divides float32 pixels: below ~1e-38 it rounds to 0 (a NaN camera for every image). ImageNet's is 0.22-0.23.
    "std": Key(True, _triple(_float(1e-3, 10.0))),
    "num_lines": Key(True, _int(1, 65536)),
    "min_line_length": Key(True, _float(0.0, 1e6)),
    "samples_per_segment": Key(True, _int(1, 1024)),
    "msda": Key(False, _choice(MSDA_MODES)),
    "op_domain": Key(False, _text(128)),
    "opset": Key(True, _int(1, 1000)),
    "exporter_version": Key(False, _text(128)),
    "checkpoint_sha256": Key(False, _sha256),
    "random_weights": Key(True, _bool),
    "aux_layers": Key(True, _int(0, 64)),
    "output_semantics": Key(True, _semantics),
    "schema_version": Key(True, _int(1, 2**31)),
}


def _fail(source: str, key: str, why: str, raw: str) -> ModelMetadataError:
    shown = raw if len(raw) <= 60 else raw[:57] + "..."
    return ModelMetadataError(f"{source}: metadata key '{PREFIX}{key}' {why} (got {shown!r}); the file is "
                              "malformed or was not written by this sofi-edge: re-export it with `sofi-edge export`.")


def parse_props(ours: dict[str, str], source: str = "model") -> dict[str, Any]:
    """``{key: raw string}`` (prefix stripped) → validated ModelSpec keyword arguments.

    The schema version is checked first, so that a newer file is refused as such rather
    than for a key whose meaning may have changed.
    """
    raw_version = ours.get("schema_version")
    if raw_version is not None:
        version = _value(source, "schema_version", raw_version)
        if version > SCHEMA_VERSION:
            raise ModelMetadataError(
                f"{source} was exported by a newer sofi-edge (metadata schema {version} > {SCHEMA_VERSION}); "
                "upgrade sofi-edge.")
    missing = [k for k, spec in SCHEMA.items() if spec.required and k not in ours]
    if missing:
        raise ModelMetadataError(f"{source}: incomplete sofi-edge metadata (missing "
                                 f"{', '.join(PREFIX + k for k in missing)}); re-export the model.")
    return {key: _value(source, key, raw) for key, raw in ours.items() if key in SCHEMA}


def _value(source: str, key: str, raw: str) -> Any:
    spec = SCHEMA[key]
    if not isinstance(raw, str) or len(raw) > MAX_RAW_CHARS:
        raise _fail(source, key, f"must be a string of at most {MAX_RAW_CHARS} characters", str(raw)[:80])
    value: Any = raw
    if spec.json:
        try:
            value = json.loads(raw, parse_constant=_no_constant)
        except (ValueError, RecursionError) as exc:   # JSONDecodeError is a ValueError
            why = exc.msg if isinstance(exc, json.JSONDecodeError) else str(exc)
            raise _fail(source, key, f"is not valid JSON ({why})", raw) from None
    try:
        return spec.check(value)
    except _Bad as exc:
        raise _fail(source, key, str(exc), raw) from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number JSON allows")
