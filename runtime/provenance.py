"""Where a model comes from: the installed sofi-edge version and file digests.

The exporter writes both into a model's metadata (``exporter_version``, ``checkpoint_sha256``);
the benchmarks key their export cache on them.
"""
from __future__ import annotations

import hashlib
from importlib import metadata as importlib_metadata
from pathlib import Path

DISTRIBUTION = "sofi-edge"


def package_version() -> str:
    """The installed sofi-edge version, or ``0+unknown`` in a checkout that is not installed."""
    try:
        return importlib_metadata.version(DISTRIBUTION)
    except importlib_metadata.PackageNotFoundError:
        return "0+unknown"


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's bytes (hex), read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
