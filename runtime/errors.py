"""The runtime's exception family: every message says what went wrong and what to do.

The base class and the native libraries' errors come from ``custom_ops.errors``.
"""
from __future__ import annotations

from custom_ops.errors import CustomOpBuildError, CustomOpLibraryError, LineDetectorError, SofiEdgeError

__all__ = ["SofiEdgeError", "CustomOpLibraryError", "CustomOpBuildError", "LineDetectorError", "ImageReadError",
           "NoSegmentsError", "ModelMetadataError", "ModelLoadError", "ProviderError", "NoVanishingPointsError",
           "DatasetError", "EvaluationError", "UnknownArchError", "ModelOutputError", "OutputValueError",
           "InvalidOptionError", "MissingExtraError", "CollectionError"]


class ImageReadError(SofiEdgeError):
    """An input image or video could not be read or decoded."""


class NoSegmentsError(SofiEdgeError):
    """The line detector found no usable segment in an image."""


class ModelMetadataError(SofiEdgeError):
    """An ONNX model lacks the metadata written by ``sofi-edge export``."""


class ModelLoadError(SofiEdgeError):
    """onnxruntime could not load a model file (missing, corrupt or not ONNX)."""


class ProviderError(SofiEdgeError):
    """A requested onnxruntime execution provider (e.g. CUDA) is not usable here."""


class NoVanishingPointsError(SofiEdgeError):
    """The classical calibrator found no reliable vanishing points (a scene without straight structure)."""


class DatasetError(SofiEdgeError):
    """A dataset folder or its split/annotation file is missing or not in the expected layout."""


class EvaluationError(SofiEdgeError):
    """An evaluation cannot run as asked (e.g. a decoder layer the model was not exported with)."""


class ModelRunError(SofiEdgeError):
    """onnxruntime failed to run a loaded model (a malformed or crafted graph, e.g. a bad level table)."""


class InputTooLargeError(ImageReadError):
    """An input image or video frame declares more pixels than the configured limit."""


class EngineError(SofiEdgeError):
    """A requested inference engine (onnxruntime, OpenVINO) is unknown or not usable here."""


class PrecisionError(EngineError):
    """A requested inference precision (e.g. bf16) is not available on this engine or CPU."""


class UnknownArchError(SofiEdgeError):
    """An architecture name that is none of the declared ones (``runtime.archs.ARCHS``)."""


class ModelOutputError(SofiEdgeError):
    """A model's outputs lack a head, or declare semantics, that decoding needs (re-export the model)."""


class OutputValueError(SofiEdgeError):
    """A model's outputs for one input are no camera (NaN, inf, a zero vector): that input's error, the others
    of the batch are still decoded."""


class InvalidOptionError(SofiEdgeError, ValueError):
    """An option has a value the library does not accept; the message names the choices.

    Also a ``ValueError``, so code written against the earlier plain ``ValueError`` keeps working.
    """


class MissingExtraError(SofiEdgeError):
    """An optional part (e.g. Ray for ``calibrate --ray``) is not installed; the message names the extra."""


class CollectionError(SofiEdgeError):
    """A collection run cannot start or go on (bad output folder, cluster too small, inconsistent resume)."""


class InvalidSegmentsError(InvalidOptionError):
    """Segments given to a calibrator are not a finite numeric ``[N, 4]`` array."""
