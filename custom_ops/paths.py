"""Where the native libraries are built and the onnxruntime headers are cached.

``$SOFI_EDGE_CACHE``, when set, holds both (``build/`` and ``headers/``) and is
then the only place looked at; otherwise they live inside this package
(``custom_ops/_build/``, ``custom_ops/_headers/``), which an install ships.

``$SOFI_EDGE_SANITIZE=1`` selects the sanitizer build (ASan + UBSan) instead, in a
folder of its own (``_build_sanitize/``, or ``build-sanitize/`` in the cache): the
build writes there and every binding loads from there, so the same tests run
against it (under ``LD_PRELOAD`` of libasan, see tests/sanitize/run.sh).
"""
from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR: Path = Path(__file__).resolve().parent
CACHE_ENV: str = "SOFI_EDGE_CACHE"
SANITIZE_ENV: str = "SOFI_EDGE_SANITIZE"
BUILD_COMMAND: str = "python -m custom_ops.build"


def _cache_root() -> Path | None:
    value = os.environ.get(CACHE_ENV, "").strip()
    return Path(value).expanduser().resolve() if value else None


def sanitize_mode() -> bool:
    """Whether ``$SOFI_EDGE_SANITIZE`` selects the sanitizer build."""
    return os.environ.get(SANITIZE_ENV, "").strip().lower() in ("1", "on", "yes", "true")


def build_dir() -> Path:
    """Folder of the built shared libraries (the sanitizer build's own in sanitize mode)."""
    root = _cache_root()
    name = "build-sanitize" if sanitize_mode() else "build"
    return root / name if root else PACKAGE_DIR / ("_build_sanitize" if sanitize_mode() else "_build")


def headers_dir() -> Path:
    """Folder the onnxruntime C/C++ headers are unpacked into when fetched."""
    root = _cache_root()
    return root / "headers" if root else PACKAGE_DIR / "_headers"


def library_file(name: str, directory: Path | None = None) -> Path:
    """Path of library ``name`` in ``directory`` (default: :func:`build_dir`)."""
    return (directory or build_dir()) / f"libsofi_edge_{name}.so"
