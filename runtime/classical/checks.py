"""Checks of the classical calibrator's tuning (``VPParams``, ``HorizonParams``) at construction.

A value out of its range would otherwise surface as a ``ZeroDivisionError`` or a math domain error
on the first image, or silently as a camera of 0.006° FoV (a negative prior FoV); each is refused
with an ``InvalidOptionError`` naming the field and its range, written as an interval.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import fields

from runtime.errors import InvalidOptionError
from runtime.pipeline.limits import is_integer


def _within(value: float, interval: str) -> bool:
    """``value`` in ``interval``, written ``"(0, 90)"``, ``"[1, 65536]"``, ``"[0, inf)"``."""
    lo_text, hi_text = interval[1:-1].split(",")
    lo, hi = float(lo_text), float(hi_text)
    above = value > lo if interval[0] == "(" else value >= lo
    below = value < hi if interval[-1] == ")" else value <= hi
    return above and below


def check_fields(obj: object, ranges: dict[str, tuple[type, str]]) -> None:
    """Each field ``ranges`` names is a finite number of its kind (``int`` or ``float``) in its interval."""
    name = type(obj).__name__
    for field in fields(obj):
        if field.name not in ranges:
            continue
        kind, interval = ranges[field.name]
        value = getattr(obj, field.name)
        integral = is_integer(value)                       # compared exactly: float() overflows past 1e308
        ok_kind = integral if kind is int else isinstance(value, numbers.Real) and not isinstance(value, bool)
        if not ok_kind or not (integral or math.isfinite(value)) or not _within(value, interval):
            what = "an integer" if kind is int else "a finite number"
            raise InvalidOptionError(f"{name}.{field.name} must be {what} in {interval}, got {value!r}.")
