"""Step 1 — the image: read it, crop or resize it, normalise it for the network.

Two protocols map a W×H photo to the square network input:

* ``"crop"`` (default, the official Horizon-Lines-in-the-Wild loader): centre-crop
  a square of side ``min(W, H)`` (offset ``floor(long/2 - short/2)``), then resize.
  The lines still come from the whole image, normalised by the short side, so the
  crop and the line frame coincide (a segment outside the crop gets |x| > 1).
* ``"resize"`` (the official Google Street View loader, used by the fixtures):
  resize the whole image, which stretches a non-square photo.

Either way: ``cv2.resize`` (INTER_LINEAR) to ``size``×``size``, BGR→RGB, /255,
ImageNet mean/std, CHW float32.

Pixel limit: an input larger than ``max_pixels`` (default ``MAX_PIXELS``, 100 MP,
more than any camera sensor in use) is refused before it is decoded, from the size
its header declares (``runtime.pipeline.image_header``, which reads every format
OpenCV's wheel decodes); a file whose size its header does not tell is refused too.
OpenCV's own limit (``OPENCV_IO_MAX_IMAGE_PIXELS``, 2^30 unless set before OpenCV is
loaded: it is read once, then) is all that holds with ``max_pixels=None``.
"""
from __future__ import annotations

import contextlib
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from runtime import constants as C
from runtime.errors import ImageReadError, InputTooLargeError, InvalidOptionError
from runtime.pipeline.image_header import MAX_JPEG_SCANS, JpegMarkersError, declared_size, jpeg_scans_over, late_size

PROTOCOLS: tuple[str, ...] = ("crop", "resize")
DEFAULT_IMAGE_PROTOCOL = "crop"      # the official HLW loader's; Calibrator's and the CLI's default
MAX_PIXELS: int = C.MAX_IMAGE_PIXELS
OPENCV_PIXELS_ENV: str = "OPENCV_IO_MAX_IMAGE_PIXELS"
HEADER_BYTES: int = 65536        # the head the size probes read first; a TIFF's IFD or a JPEG's frame header
                                 # beyond it is read where it lies (``late_size``)
# A file is read whole before it is decoded (some formats keep their size at the end), so its length is
# held to what an image within the pixel limit can take: 16 bytes a pixel (float32 RGBA, uncompressed) and
# 16 MiB of metadata. A 1.2 GB file of junk was read in full before "not a readable image".
FILE_BYTES_PER_PIXEL: int = 16
FILE_SLACK_BYTES: int = 1 << 24
READ_CHUNK_BYTES = 1 << 20            # a file that grows while it is read is read on in these
PROBED_FORMATS = "JPEG, PNG, TIFF, WebP, BMP, GIF, PNM/PAM/PFM, Sun raster, Radiance HDR or JPEG 2000"


def check_pixels(width: int, height: int, max_pixels: int | None, what: str) -> None:
    """Raise InputTooLargeError when ``width`` × ``height`` exceeds ``max_pixels`` (None: no limit)."""
    if max_pixels is not None and width * height > max_pixels:
        raise InputTooLargeError(
            f"{what} is {width}x{height} = {width * height / 1e6:.1f} MP, over the limit of "
            f"{max_pixels / 1e6:g} MP; refused before decoding. If it is a real photo, raise the limit "
            f"(--max-pixels, or max_pixels= in the API) or downscale it.")


def decode_image(data: np.ndarray, what: str, max_pixels: int | None = MAX_PIXELS) -> np.ndarray:
    """BGR image from encoded bytes (uint8 ``[N]``); ``what`` names the input in errors.

    The size the header declares is checked against ``max_pixels`` before anything is decoded.
    """
    probe = max_pixels is not None and data.size > 0
    if probe and bytes(data[4:8]) == b"ftyp":
        # ISO-BMFF: AVIF (or HEIF). OpenCV's AVIF reader claims any file with "ftyp" there before its
        # HDR, JPEG or TIFF readers look, so a header of theirs in front must not vouch for it.
        raise ImageReadError(
            f"{what}: an AVIF, whose decoded size is set inside its AV1 stream and cannot be checked before "
            "decoding (its boxes need not match it); convert it to PNG or JPEG, or turn the pixel limit off "
            "(--max-pixels 0, max_pixels=None) for files you trust.")
    size = declared_size(data[:HEADER_BYTES].tobytes()) if probe else None
    if size is None and probe:                    # a TIFF's IFD after the image data, a JPEG's after big metadata
        try:
            size = late_size(memoryview(np.ascontiguousarray(data).reshape(-1)))
        except JpegMarkersError as exc:
            raise ImageReadError(f"{what}: refused: its JPEG header has {exc} (no photo has so many), so "
                                 "its size cannot be checked before decoding.") from None
    if size is not None:
        check_pixels(size[0], size[1], max_pixels, f"{what}: the image")
        if bytes(data[:2]) == b"\xff\xd8" and jpeg_scans_over(memoryview(np.ascontiguousarray(data).reshape(-1))):
            raise ImageReadError(f"{what}: refused: the JPEG has more than {MAX_JPEG_SCANS} scans (a photo has about "
                                 "10; each is a pass over the whole image, so decoding would take minutes).")
    elif probe:                                   # OpenCV would decode it unchecked (its own limit is 2^30)
        raise ImageReadError(
            f"{what}: not a readable image (its header is not that of a {PROBED_FORMATS} file whose pixel size "
            "can be checked before decoding, or it is cut short); pass a JPEG, PNG, TIFF or WebP file.")
    try:
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH) if data.size else None
    except cv2.error as exc:
        if "CV_IO_MAX_IMAGE_PIXELS" in str(exc):
            raise InputTooLargeError(
                f"{what}: the image has more pixels than OpenCV's own limit ({OPENCV_PIXELS_ENV}, 2^30 unless "
                "set before the process starts); raise that variable if it is a real photo.") from None
        if "Insufficient memory" in str(exc):
            raise _too_large(what) from None
        raise ImageReadError(f"{what}: OpenCV cannot decode it ({' '.join(str(exc).split())[-200:]}).") from None
    if bgr is None:
        raise ImageReadError(
            f"{what}: not a readable image (OpenCV cannot decode it); pass a JPEG, PNG, BMP, TIFF or WebP file.")
    bgr = to_8bit(bgr, what)
    if bgr.ndim == 2:                            # IMREAD_COLOR still gives one channel for a gray PFM
        return cv2.cvtColor(bgr, cv2.COLOR_GRAY2BGR)
    if bgr.shape[2] == 4:
        return cv2.cvtColor(bgr, cv2.COLOR_BGRA2BGR)
    return bgr


def to_8bit(image: np.ndarray, what: str = "the image") -> np.ndarray:
    """8 bits from a decoded image of any depth, using the range its data fill: a 16-bit image is shifted
    right by (bits in use − 8) — 8 for a full-range one, as IMREAD_COLOR does (PNG bit for bit; for a TIFF,
    which OpenCV rounds, within one level) — but 4 for 12-bit data stored in 16 bits, which that made
    nearly black (a maximum of 15, no segments). A float image (PFM, HDR, a colour float TIFF) is scaled
    so that [0, max(1, its maximum)] spans 0–255; a signed one by its own range."""
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        top = int(image.max())
        return (image >> max(top.bit_length() - 8, 0)).astype(np.uint8)
    if image.dtype.kind == "f":
        finite = np.isfinite(image)
        if not finite.all():
            raise ImageReadError(f"{what}: the image holds NaN or infinite values; not a photo to calibrate.")
        top = max(float(image.max()), 1.0)
        return np.clip(np.rint(image * (255.0 / top)), 0, 255).astype(np.uint8)
    if image.dtype.kind in "iu":                 # signed 16-bit TIFFs (any other integer depth): by their range
        low, top = int(image.min()), int(image.max())
        span = max(top - low, 1)
        return ((image.astype(np.float64) - low) * (255.0 / span)).round().astype(np.uint8)
    raise ImageReadError(f"{what}: decoded to {image.dtype} pixels, which sofi-edge does not read.")


def load_bgr(image: np.ndarray | str | Path, max_pixels: int | None = MAX_PIXELS) -> np.ndarray:
    """A uint8 BGR image ``[H, W, 3]`` from a path or an array (gray and BGRA are converted).

    A file that declares more than ``max_pixels`` pixels raises InputTooLargeError before it
    is decoded (None: no limit); arrays are already decoded and pass as they are.
    """
    if isinstance(image, (bytes, bytearray, memoryview)):
        raise ImageReadError("the image is given as bytes: pass a path as str or Path, or an encoded file's bytes "
                             "through decode_image(np.frombuffer(data, np.uint8), name).")
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        try:
            if not path.is_file():
                raise ImageReadError(f"{path}: {'a folder, not an image file' if path.is_dir() else 'no such file'}; "
                                     "check the path.")
            # Reading the bytes and decoding them, unlike imread, also handles non-ASCII paths.
            data = _read_file(path, max_pixels)
        except OSError as exc:                     # a name too long, EIO, EACCES: this input's, not the batch's
            raise ImageReadError(f"{path}: cannot read it ({exc.strerror or exc}).") from None
        return decode_image(data, str(path), max_pixels)
    if image is None:
        raise ImageReadError("the image is None; pass a path or a uint8 BGR array (cv2.imread returns None for a "
                             "file it cannot read).")
    arr = np.asarray(image)
    if arr.ndim == 0:                                # ascontiguousarray would make it [1] and the message wrong
        raise ImageReadError(f"image array has shape (): a single {arr.dtype} value, not an image.")
    if arr.ndim == 3 and arr.shape[2] == 1:          # [H, W, 1]: gray with its channel axis kept
        arr = arr[:, :, 0]
    # OpenCV's binding dereferences NULL when it cannot copy a strided view (under a memory limit); a
    # copy of ours fails as a MemoryError instead, which the calibrators report for this input.
    arr = np.ascontiguousarray(arr)
    if arr.size == 0:
        raise ImageReadError(f"image array has shape {arr.shape}: it holds no pixels.")
    if arr.dtype != np.uint8:
        raise ImageReadError(f"image array has dtype {arr.dtype}; pass uint8 BGR (as cv2.imread returns).")
    if arr.ndim == 2:
        return cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR)
    if arr.ndim == 3 and arr.shape[2] == 3:
        return arr
    if arr.ndim == 3 and arr.shape[2] == 4:
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2BGR)
    raise ImageReadError(f"image array has shape {arr.shape}; pass [H, W, 3] BGR, [H, W, 4] BGRA or [H, W] gray.")


@contextmanager
def out_of_memory_is_this_inputs(image) -> Iterator[None]:
    """Turn running out of memory on one input (numpy's MemoryError, OpenCV's "Insufficient memory")
    into that input's InputTooLargeError, so a batch goes on with the others."""
    try:
        yield
    except MemoryError:
        raise _too_large(image) from None
    except cv2.error as exc:
        if "Insufficient memory" not in str(exc):
            raise
        raise _too_large(image) from None


def _too_large(image) -> InputTooLargeError:
    where = f"{image}: " if isinstance(image, (str, os.PathLike)) else ""
    return InputTooLargeError(f"{where}out of memory while calibrating this image; downscale it or lower the pixel "
                              "limit (max_pixels / --max-pixels)")


def max_file_bytes(max_pixels: int | None) -> int | None:
    """The longest image file read under ``max_pixels`` (None: no limit)."""
    return None if max_pixels is None else max_pixels * FILE_BYTES_PER_PIXEL + FILE_SLACK_BYTES


def _read_file(path: Path, max_pixels: int | None) -> np.ndarray:
    """The bytes of ``path`` as uint8 ``[N]``, at most ``max_file_bytes(max_pixels)`` of them (read so, not
    after a size check alone: the file may grow while it is read)."""
    limit = max_file_bytes(max_pixels)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        too_long = limit is not None and size > limit
        if too_long:
            data = b""
        elif limit is None:
            data = f.read()
        else:
            # Not f.read(limit + 1): it reserves that much first (1.6 GB at the default limit), which failed
            # small files where memory is capped; the file's size, then chunks if it grew meanwhile.
            chunks, got, want = [], 0, size + 1
            while got <= limit and (chunk := f.read(min(want, limit + 1 - got))):
                chunks.append(chunk)
                got += len(chunk)
                want = READ_CHUNK_BYTES
            data = b"".join(chunks) if len(chunks) != 1 else chunks[0]
    if too_long or limit is not None and len(data) > limit:
        raise InputTooLargeError(
            f"{path}: the file is over {limit} bytes, more than an image within the pixel limit of "
            f"{max_pixels / 1e6:g} MP takes ({FILE_BYTES_PER_PIXEL} bytes a pixel and {FILE_SLACK_BYTES >> 20} MiB "
            "of metadata); refused before decoding. Raise --max-pixels (max_pixels= in the API) if it is a real "
            "photo.")
    return np.frombuffer(data, dtype=np.uint8)


def save_image(path: str | Path, image: np.ndarray, params: list[int] | None = None, exclusive: bool = False) -> bool:
    """``cv2.imwrite`` by another road: encoded by OpenCV (format from the suffix), written by Python, since
    OpenCV's binding crashes on a file name that is not UTF-8. False when OpenCV cannot encode it; OSError
    when the file cannot be written (FileExistsError, with ``exclusive``, when it is there)."""
    ok, data = cv2.imencode(Path(path).suffix or ".png", image, params or [])
    if ok:
        encoded = data.tobytes()                  # before the file exists: a MemoryError leaves nothing behind
        f = open(path, "xb" if exclusive else "wb")      # FileExistsError: that file is not ours to remove
        try:
            with f:
                f.write(encoded)           # a full disk may say so here or only at close
        except OSError:                           # no half-written image is left under the name
            with contextlib.suppress(OSError):
                os.unlink(path)
            raise
    return bool(ok)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 gray ``[H, W]`` as the official code makes it (``COLOR_BGR2GRAY``); 2-D input passes through."""
    if image.ndim == 2:
        return image
    return cv2.cvtColor(load_bgr(image), cv2.COLOR_BGR2GRAY)


def center_crop(image: np.ndarray) -> np.ndarray:
    """The central ``min(H, W)`` square of ``image`` (a view), offset ``floor(long/2 - short/2)``."""
    h, w = image.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    return image[top:top + side, left:left + side]


def network_input(bgr: np.ndarray, size: int = C.INPUT_SIZE, mean=C.IMAGENET_MEAN, std=C.IMAGENET_STD,
                  protocol: str = DEFAULT_IMAGE_PROTOCOL) -> np.ndarray:
    """``[3, size, size]`` float32: RGB, /255, (x - mean)/std, after the protocol's crop and resize."""
    if protocol not in PROTOCOLS:
        raise InvalidOptionError(f"unknown image protocol {protocol!r}; choose one of {PROTOCOLS}.")
    src = center_crop(bgr) if protocol == "crop" else bgr
    # Resizing BGR and flipping afterwards equals the official resize of the RGB image (per-channel op).
    resized = cv2.resize(np.ascontiguousarray(src), (size, size), interpolation=cv2.INTER_LINEAR)
    rgb = resized[:, :, ::-1].astype(np.float32) / 255
    # Same operation order as ToTensor + Normalize, so the result is bit-identical to the official input.
    x = (rgb - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))
