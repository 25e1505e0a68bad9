"""The runtime's exception family: every message says what went wrong and what to do."""
from __future__ import annotations


class SofiEdgeError(Exception):
    """Base class of all sofi-edge errors."""


class ImageReadError(SofiEdgeError):
    """An input image or video could not be read or decoded."""


class NoSegmentsError(SofiEdgeError):
    """The line detector found no usable segment in an image."""


class ModelMetadataError(SofiEdgeError):
    """An ONNX model lacks the metadata written by ``sofi-edge export``."""


class CustomOpLibraryError(SofiEdgeError):
    """A model needs the native MSDeformAttn library and it is not available."""


class CustomOpBuildError(SofiEdgeError):
    """A native custom-op library could not be built (compiler or headers missing, compile error)."""


class ModelLoadError(SofiEdgeError):
    """onnxruntime could not load a model file (missing, corrupt or not ONNX)."""


class ProviderError(SofiEdgeError):
    """A requested onnxruntime execution provider (e.g. CUDA) is not usable here."""


class LineDetectorError(SofiEdgeError):
    """A requested line-detector backend is not available on this machine."""


class NoVanishingPointsError(SofiEdgeError):
    """The classical calibrator found no reliable vanishing points (a scene without straight structure)."""


class DatasetError(SofiEdgeError):
    """A dataset folder or its split/annotation file is missing or not in the expected layout."""


class EvaluationError(SofiEdgeError):
    """An evaluation cannot run as asked (e.g. a decoder layer the model was not exported with)."""


class EngineError(SofiEdgeError):
    """A requested inference engine (onnxruntime, OpenVINO) is unknown or not usable here."""


class PrecisionError(EngineError):
    """A requested inference precision (e.g. bf16) is not available on this engine or CPU."""


class MissingExtraError(SofiEdgeError):
    """An optional part (e.g. Ray for ``calibrate --ray``) is not installed; the message names the extra."""


class CollectionError(SofiEdgeError):
    """A collection run cannot start or go on (bad output folder, cluster too small, inconsistent resume)."""
