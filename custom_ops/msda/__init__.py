"""The MSDeformAttn custom-op library for onnxruntime: where it is, and registering it.

The library registers ``sofi_edge::MSDeformAttn`` (opset 1) for onnxruntime's CPU
execution provider (and CUDA where it was built with it). Build it with
``python -m custom_ops.build``; ``pip install`` builds it too. Importing this
package needs neither torch nor onnxruntime, and nothing else of sofi-edge:
sessions are made by ``runtime.pipeline.session.open_session``, which registers it.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from custom_ops.errors import CustomOpLibraryError
from custom_ops.msda.constants import DOMAIN, OP, OP_VERSION
from custom_ops.paths import BUILD_COMMAND, library_file

if TYPE_CHECKING:
    import onnxruntime

__all__ = ["BUILD_COMMAND", "DOMAIN", "OP", "OP_VERSION", "library_path", "register"]


def library_path(name: str = "msda") -> Path:
    """Path of the built shared library ``name``; raises ``CustomOpLibraryError`` if missing."""
    path = library_file(name)
    if not path.is_file():
        what = f"{DOMAIN}::{OP} custom-op" if name == "msda" else f"`{name}`"
        raise CustomOpLibraryError(
            f"the native {what} library is not built ({path} does not exist). "
            f"Build it from the sofi-edge source tree with `{BUILD_COMMAND}` (or reinstall with "
            f"`pip install -e .`); it needs g++ and onnxruntime's C/C++ headers, taken from "
            f"$ONNXRUNTIME_INCLUDE_DIR or fetched from Debian's archive.")
    return path


def register(session_options: "onnxruntime.SessionOptions") -> None:
    """Register the MSDeformAttn library with ``session_options`` (before creating the session)."""
    session_options.register_custom_ops_library(str(library_path("msda")))
