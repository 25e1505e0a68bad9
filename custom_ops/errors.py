"""The base of sofi-edge's exception family and the native libraries' own errors.

``SofiEdgeError`` is defined here, in the lowest layer, so that the native bindings
(which import nothing else of the project) raise members of the same family as the
runtime: ``runtime.errors`` re-exports these and adds the pipeline's errors.
"""
from __future__ import annotations


class SofiEdgeError(Exception):
    """Base class of all sofi-edge errors."""


class CustomOpLibraryError(SofiEdgeError):
    """A model needs the native MSDeformAttn library and it is not available."""


class CustomOpBuildError(SofiEdgeError):
    """A native custom-op library could not be built (compiler or headers missing, compile error)."""


class LineDetectorError(SofiEdgeError):
    """A requested line-detector backend is not available on this machine, or was given bad parameters."""
