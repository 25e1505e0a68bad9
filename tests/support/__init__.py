"""Helpers shared by the test modules: the official fixtures, small hand-built models, photos.

Imported as ``tests.support.<module>``; pytest fixtures that wrap them live in ``tests/conftest.py``.
"""
from __future__ import annotations

from pathlib import Path

REPO: Path = Path(__file__).resolve().parents[2]     # the source checkout's root
