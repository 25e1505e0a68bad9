"""Native onnxruntime kernels of sofi-edge (C++ custom-op libraries).

The MSDeformAttn library registers ``sofi_edge::MSDeformAttn`` (opset 1) for
onnxruntime's CPU execution provider (and CUDA where it was built with it).
Build it with ``python -m custom_ops.build``; ``pip install`` builds it too.
Importing this package needs neither torch nor onnxruntime.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from custom_ops.paths import BUILD_COMMAND, library_file
from runtime.constants import MSDA_DOMAIN, MSDA_OP
from runtime.errors import CustomOpLibraryError

if TYPE_CHECKING:
    import onnxruntime

__all__ = ["BUILD_COMMAND", "library_path", "register", "inference_session"]


def library_path(name: str = "msda") -> Path:
    """Path of the built shared library ``name``; raises ``CustomOpLibraryError`` if missing."""
    path = library_file(name)
    if not path.is_file():
        what = f"{MSDA_DOMAIN}::{MSDA_OP} custom-op" if name == "msda" else f"`{name}`"
        raise CustomOpLibraryError(
            f"the native {what} library is not built ({path} does not exist). "
            f"Build it from the sofi-edge source tree with `{BUILD_COMMAND}` (or reinstall with "
            f"`pip install -e .`); it needs g++ and onnxruntime's C/C++ headers, taken from "
            f"$ONNXRUNTIME_INCLUDE_DIR or fetched from Debian's archive.")
    return path


def register(session_options: "onnxruntime.SessionOptions") -> None:
    """Register the MSDeformAttn library with ``session_options`` (before creating the session)."""
    session_options.register_custom_ops_library(str(library_path("msda")))


def inference_session(model: str | Path | bytes, sess_options: "onnxruntime.SessionOptions | None" = None,
                      providers: list[Any] | None = None) -> "onnxruntime.InferenceSession":
    """An ``InferenceSession`` with the MSDeformAttn library registered when it is built, and the
    runtime's CPU choice of onnxruntime fusions (``runtime.pipeline.session.disabled_optimizers``).

    A model without the custom op loads either way; one that needs it while
    the library is missing raises ``CustomOpLibraryError`` saying how to build it.
    """
    import onnxruntime

    options = sess_options if sess_options is not None else onnxruntime.SessionOptions()
    missing: CustomOpLibraryError | None = None
    try:
        register(options)
    except CustomOpLibraryError as exc:
        missing = exc
    from runtime.pipeline.session import disabled_optimizers

    source = str(model) if isinstance(model, Path) else model
    wanted = providers or ["CPUExecutionProvider"]
    try:
        return onnxruntime.InferenceSession(source, options, providers=wanted,
                                            disabled_optimizers=disabled_optimizers(wanted))
    except Exception as exc:  # onnxruntime raises its own pybind exception types
        if missing is not None and MSDA_OP in str(exc):
            raise CustomOpLibraryError(f"this model uses {MSDA_DOMAIN}::{MSDA_OP}, but {missing}") from exc
        raise
