"""The focal length a photo's EXIF records, read from the file's metadata (numbers only, nothing decoded).

Phones and most cameras write the 35 mm-equivalent focal (``FocalLengthIn35mmFilm``); many compacts write
the true focal and the sensor's pixel density instead (``FocalLength``, ``FocalPlaneXResolution``). Either
gives the focal in pixels to about 10 % — a prior for the classical calibrator, not a calibration
(crops and a body's rounding move it). Read from JPEG (APP1 ``Exif``, before the scan), PNG
(``eXIf``, before or after the image data: the PNG specifications have said both), WebP (``EXIF``, which
follows the image data) and TIFF files (the file is itself the structure, its IFDs often after the image
data). A file is read only where it is looked at (``_Bytes``, unbuffered): the chunk headers walked and the
IFDs, a JPEG's segment heads, never the image data. The EXIF block is a small TIFF structure of which only
IFD0 and its Exif IFD are visited (no chains, so no loops), each offset checked against the block; a TIFF
file's own IFD0 also gives the image's size and TIFF/EP's lens tags.

A block that is malformed is reported (``ExifError``, naming the cause); the calibrator then ignores it and
says so in the result: metadata never costs a photo its calibration.
"""
from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

from runtime.errors import InvalidOptionError, SofiEdgeError
from runtime.pipeline.image_header import JpegMarkersError, jpeg_segments
from runtime.pipeline.limits import finite_float

FRAME_35MM_DIAGONAL = math.hypot(36.0, 24.0)   # mm: the 35 mm-equivalent focal is relative to this diagonal
MAX_ENTRIES = 1024                 # entries of one IFD; real ones hold tens
MAX_CHUNKS = 1 << 16               # chunks of a PNG or WebP walked to find the block (a PNG written in 8 KiB
                                   # IDAT chunks holds thousands; each costs one 8-byte read)
TURNING_ORIENTATIONS = frozenset({5, 6, 7, 8})   # Orientation values that swap width and height (OpenCV
                                                 # applies them when it decodes)
_EXIF_IFD, _ORIENTATION = 0x8769, 0x0112        # IFD0 tags
_FOCAL_35, _FOCAL, _PLANE_X, _PLANE_UNIT = 0xA405, 0x920A, 0xA20E, 0xA210   # Exif IFD tags
_PIXEL_X, _PIXEL_Y, _DIGITAL_ZOOM = 0xA002, 0xA003, 0xA404
# A TIFF file's own IFD0 describes the image (ImageWidth, ImageLength) and, in TIFF/EP, the lens: FocalLength as
# in Exif, the sensor density under other numbers. Read as the Exif tags they stand for.
_TIFF_EP = {0x0100: _PIXEL_X, 0x0101: _PIXEL_Y, _FOCAL: _FOCAL, 0x920E: _PLANE_X, 0x9210: _PLANE_UNIT}
_MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}   # FocalPlaneResolutionUnit: inch, cm, (mm, µm)
_TYPES = {3: "H", 4: "I", 5: "II", 8: "h", 9: "i", 10: "ii", 11: "f", 12: "d", 13: "I"}   # the numeric TIFF
# types: SHORT, LONG, RATIONAL, SSHORT, SLONG, SRATIONAL, FLOAT, DOUBLE, IFD (strings, bytes… are not read)


class ExifError(SofiEdgeError):
    """A file's EXIF block is malformed (an offset outside it, an unknown byte order, …)."""


@dataclass(frozen=True)
class ExifFocal:
    """What an EXIF block says of the lens (None: the tag is absent or holds no usable number)."""

    focal_35mm: float | None = None          # mm, 35 mm-equivalent (FocalLengthIn35mmFilm)
    focal_mm: float | None = None            # mm, the lens's (FocalLength)
    plane_px_per_mm: float | None = None     # the sensor's pixels per mm at the recorded size (FocalPlaneXResolution)
    pixel_size: tuple[int, int] | None = None   # the recorded image's size (PixelX/YDimension)
    digital_zoom: float | None = None        # DigitalZoomRatio (None: absent, or 0: none used)
    orientation: int | None = None           # Orientation (5–8: the decoded image is turned by 90°)

    def __post_init__(self) -> None:
        # Built by a caller too (calibrate(exif=...)): a value that is no finite number > 0 is refused here, so
        # that focal_px can neither divide by zero nor overflow.
        for name in ("focal_35mm", "focal_mm", "plane_px_per_mm", "digital_zoom"):
            v = getattr(self, name)
            if v is not None and _positive_float(v) is None:
                raise InvalidOptionError(f"ExifFocal.{name} must be a finite number > 0 or None, got {v!r}.")
        size = self.pixel_size
        if size is not None and not (isinstance(size, tuple) and len(size) == 2 and all(
                isinstance(v, int) and not isinstance(v, bool) and 0 < v < 2**32 for v in size)):
            raise InvalidOptionError(f"ExifFocal.pixel_size must be two integers from 1 to 2^32 − 1, got {size!r}.")
        if self.orientation is not None and (isinstance(self.orientation, bool) or not isinstance(self.orientation, int)):
            raise InvalidOptionError(f"ExifFocal.orientation must be an integer or None, got {self.orientation!r}.")

    def focal_px(self, width: int, height: int) -> tuple[float | None, str]:
        """The focal in pixels of the decoded ``width`` × ``height`` image and how it was found — or None and
        why not. A recorded size whose aspect differs from the image's means a crop (or, turned by 90°, an
        Orientation of 5–8, which the decoder applied), and a crop changes the 35 mm equivalent: then nothing."""
        if width < 1 or height < 1:
            return None, f"a {width}x{height} image has no focal"
        scale = 1.0
        if self.pixel_size is not None:
            pw, ph = self.pixel_size
            if not _same_aspect(width, height, pw, ph):
                if not (self.orientation in TURNING_ORIENTATIONS and _same_aspect(width, height, ph, pw)):
                    return None, (f"EXIF records a {pw}x{ph} image and this one is {width}x{height}: cropped, so "
                                  "its focal is not the recorded one")
                pw, ph = ph, pw
            scale = width / pw
        if self.focal_35mm is not None:
            focal, how = self.focal_35mm * math.hypot(width, height) / FRAME_35MM_DIAGONAL, \
                f"EXIF FocalLengthIn35mmFilm {self.focal_35mm:g} mm"
        elif self.focal_mm is not None and self.plane_px_per_mm is not None and self.pixel_size is not None:
            if self.digital_zoom is not None and self.digital_zoom != 1:
                # Whether a camera's FocalPlaneXResolution counts the zoomed image's pixels or the sensor's is
                # not settled by the standard: rather no prior than one that may be off by the zoom.
                return None, (f"EXIF DigitalZoomRatio {self.digital_zoom:g}: the sensor density may or may not "
                              "include it")
            focal, how = self.focal_mm * self.plane_px_per_mm * scale, \
                f"EXIF FocalLength {self.focal_mm:g} mm at {self.plane_px_per_mm:g} px/mm"
        else:
            return None, "EXIF holds no focal (FocalLengthIn35mmFilm, or FocalLength with FocalPlaneXResolution)"
        return (focal, how) if _positive_float(focal) is not None else (None, f"{how} gives no finite focal")


def _positive_float(v) -> float | None:
    """``v`` as a float when it is a finite number > 0 (not a bool), else None."""
    x = finite_float(v)
    return x if x is not None and x > 0 else None


def _same_aspect(w: int, h: int, pw: int, ph: int) -> bool:
    """Do ``w``×``h`` and ``pw``×``ph`` have the same aspect ratio, within 1 % (rounding of a resize)?"""
    return abs(math.log((w * ph) / (h * pw))) <= 0.01


def read_exif_focal(data: bytes) -> ExifFocal | None:
    """The lens fields of the EXIF block in ``data`` (a file's bytes, all of them: a PNG's, WebP's or TIFF's
    block may follow the image data, and a JPEG's large metadata segments), or None when it has none.

    Raises ExifError for a block that is there but malformed."""
    return _read(_Bytes(data))


def exif_focal_of_file(path: str | Path) -> ExifFocal | None:
    """``read_exif_focal`` of the file ``path``, read where the block may lie, not whole (OSError as open()
    and reading raise it)."""
    with open(path, "rb", buffering=0) as fh:     # unbuffered: a seek and an 8-byte read cost 8 bytes, not 8 KiB
        return _read(_Bytes(fh))


def _read(d: _Bytes) -> ExifFocal | None:
    found = _exif_block(d)
    return None if found is None else _parse_tiff(*found)


def exif_reading(image: str | Path | bytes) -> ExifFocal | ExifError | None:
    """The EXIF lens fields of a file (a path, or its bytes), the ExifError of a malformed block (a value: the
    photo is calibrated all the same, and the result says why its EXIF was ignored), or None."""
    try:
        return read_exif_focal(image) if isinstance(image, bytes) else exif_focal_of_file(image)
    except ExifError as exc:
        return exc
    except OSError as exc:                            # the image itself was read: only its metadata is lost
        return ExifError(f"its EXIF could not be read ({exc})")


# --------------------------------------------------------------------------- containers

class _Bytes:
    """Bytes ``[start, start + size)`` of a bytes object or of a file opened for reading (a real one: its size
    is ``fstat``'s), which is read only where it is sliced: ``len()``, ``[a:b]`` (as bytes, clipped to the
    span, as a bytes object's are) and ``part()``."""

    def __init__(self, source: bytes | bytearray | memoryview | BinaryIO, start: int = 0, size: int | None = None) -> None:
        if isinstance(source, (bytearray, memoryview)):
            source = bytes(source)
        self._source, self._start = source, start
        if size is None:
            size = len(source) if isinstance(source, bytes) else os.fstat(source.fileno()).st_size
        self._size = size

    def __len__(self) -> int:
        return self._size

    def __getitem__(self, where: slice) -> bytes:
        a, b, _ = where.indices(self._size)
        if b <= a:
            return b""
        if isinstance(self._source, bytes):
            return self._source[self._start + a:self._start + b]
        self._source.seek(self._start + a)
        out = self._source.read(b - a)
        if len(out) != b - a:                     # the file shrank after its size was taken
            raise ExifError(f"the file ended before byte {self._start + b} while its EXIF was read (it changed "
                            "meanwhile)")
        return out

    def part(self, start: int, size: int) -> _Bytes:
        """The ``size`` bytes from ``start`` (which the caller has checked to lie in this span)."""
        return _Bytes(self._source, self._start + start, size)


def _exif_block(d: _Bytes) -> tuple[_Bytes, bool] | None:
    """The TIFF-structured EXIF block of a JPEG, PNG, WebP or TIFF file and whether it is the TIFF file
    itself, or None."""
    head = d[:12]
    block = None
    if head.startswith(b"\xff\xd8"):
        block = _jpeg(d)
    elif head.startswith(b"\x89PNG\r\n\x1a\n"):
        block = _png(d)
    elif head.startswith(b"RIFF") and head[8:12] == b"WEBP":
        block = _webp(d)
    elif head[:4] in (b"II*\x00", b"MM\x00*"):
        return d, True                            # a TIFF file: IFD0 is the photo's own
    return None if block is None else (block, False)


def _jpeg(d: _Bytes) -> _Bytes | None:
    """The block of the first APP1 ``Exif`` segment before the scan, segments walked as libjpeg walks them."""
    try:
        for marker, i, length in jpeg_segments(d):
            if marker == 0xDA:                    # the scan: no metadata after it
                return None
            if marker == 0xE1 and length >= 7 and d[i + 4:i + 9] == b"Exif\x00":
                if i + 2 + length > len(d):
                    raise ExifError(f"the JPEG's EXIF segment declares {length} bytes and is cut short")
                return d.part(i + 10, max(0, length - 8))     # after "Exif\0" and its pad byte
    except JpegMarkersError as exc:
        raise ExifError(f"the JPEG has {exc}") from None
    return None


def _png(d: _Bytes) -> _Bytes | None:
    for kind, at, length in _chunks(d, 8, png=True):
        if kind == b"eXIf":
            return _chunk(d, at, length, "PNG's eXIf")
        if kind == b"IEND":
            return None
    return None


def _webp(d: _Bytes) -> _Bytes | None:
    for kind, at, length in _chunks(d, 12, png=False):
        if kind == b"EXIF":
            return _chunk(d, at, length, "WebP's EXIF")
    return None


def _chunks(d: _Bytes, i: int, png: bool) -> Iterator[tuple[bytes, int, int]]:
    """``(kind, data offset, declared length)`` of the chunks of a PNG (from ``i``, after its signature) or a
    WebP (after the RIFF header) while a whole chunk header fits in ``d``; ExifError after ``MAX_CHUNKS``."""
    for _ in range(MAX_CHUNKS):
        if i + 8 > len(d):
            return
        if png:                                   # length, type … CRC
            length, kind = struct.unpack(">I4s", d[i:i + 8])
            yield kind, i + 8, length
            i += 12 + length
        else:                                     # fourcc, size, data padded to an even size
            kind, length = struct.unpack("<4sI", d[i:i + 8])
            yield kind, i + 8, length
            i += 8 + length + (length & 1)
    raise ExifError(f"the file holds more than {MAX_CHUNKS} chunks before its EXIF or its end; not searched further")


def _chunk(d: _Bytes, start: int, length: int, what: str) -> _Bytes:
    """A chunk's EXIF block (some writers put JPEG's "Exif\\0\\0" before it), checked to lie in ``d``."""
    if start + length > len(d):
        raise ExifError(f"the {what} chunk declares {length} bytes and is cut short")
    if length >= 6 and d[start:start + 6] == b"Exif\x00\x00":
        return d.part(start + 6, length - 6)
    return d.part(start, length)


# --------------------------------------------------------------------------- the TIFF structure

def _parse_tiff(b: _Bytes, tiff_file: bool = False) -> ExifFocal | None:
    """The lens fields of the TIFF structure ``b``: an EXIF block, or (``tiff_file``) a TIFF file, which has
    no EXIF (None) when its IFD0 holds neither an Exif IFD nor TIFF/EP's lens tags."""
    owner = "the TIFF file" if tiff_file else "the EXIF block"     # what an error names
    if b[:4] == b"II*\x00":
        end = "<"
    elif b[:4] == b"MM\x00*":
        end = ">"
    else:
        raise ExifError(f"{owner} starts with {b[:4]!r}, not a TIFF header (II*\\0 or MM\\0*)")
    if len(b) < 8:
        raise ExifError(f"{owner} is {len(b)} bytes, shorter than its TIFF header")
    ifd0 = _ifd(b, end, struct.unpack(end + "I", b[4:8])[0], "IFD0", owner)
    fields = {_TIFF_EP[tag]: v for tag, v in ifd0.items() if tag in _TIFF_EP} if tiff_file else {}
    if _EXIF_IFD in ifd0:
        pointer = _ints(ifd0[_EXIF_IFD])
        if pointer is None:
            raise ExifError(f"{owner}'s ExifIFD pointer is not an offset")
        fields.update(_ifd(b, end, pointer, "Exif IFD", owner))
    elif tiff_file and _FOCAL not in fields and _PLANE_X not in fields:
        return None                               # a plain TIFF: its size, but nothing of a lens
    px, py = _ints(fields.get(_PIXEL_X)), _ints(fields.get(_PIXEL_Y))
    unit = _ints(fields.get(_PLANE_UNIT))
    plane = _positive(fields.get(_PLANE_X))
    mm_per_unit = _MM_PER_UNIT.get(2 if unit is None else unit)
    density = None if plane is None or mm_per_unit is None else plane / mm_per_unit
    orientation = _ints(ifd0.get(_ORIENTATION))
    return ExifFocal(focal_35mm=_positive(fields.get(_FOCAL_35)), focal_mm=_positive(fields.get(_FOCAL)),
                     plane_px_per_mm=None if density is None else _positive_float(density),
                     pixel_size=(px, py) if px and py and px > 0 and py > 0 else None,
                     digital_zoom=_positive(fields.get(_DIGITAL_ZOOM)),
                     orientation=orientation if orientation is not None and 1 <= orientation <= 8 else None)


def _ifd(b: _Bytes, end: str, offset: int, what: str, owner: str) -> dict[int, tuple]:
    """``{tag: (type, values)}`` of the IFD ``what`` at ``offset`` (values of the numeric types only); an error
    names ``owner``, the EXIF block or the TIFF file."""
    if offset < 8 or offset + 2 > len(b):
        raise ExifError(f"{owner}'s {what} offset {offset} lies outside its {len(b)} bytes")
    count = struct.unpack(end + "H", b[offset:offset + 2])[0]
    if count > MAX_ENTRIES or offset + 2 + 12 * count > len(b):
        raise ExifError(f"{owner}'s {what} declares {count} entries, more than its {len(b)} bytes hold")
    table = b[offset + 2:offset + 2 + 12 * count]     # one read of the whole entry table
    out: dict[int, tuple] = {}
    for k in range(count):
        at = 12 * k
        tag, kind, n = struct.unpack(end + "HHI", table[at:at + 8])
        code = _TYPES.get(kind)
        if code is None or n == 0 or n > 4:
            continue                              # not a number this module reads (strings, arrays, maker notes)
        size = struct.calcsize("<" + code)
        inline = size * n <= 4
        start = offset + 2 + at + 8 if inline else struct.unpack(end + "I", table[at + 8:at + 12])[0]
        if start + size * n > len(b):
            raise ExifError(f"{owner}'s {what} tag 0x{tag:04X} points at bytes {start}–{start + size * n}, "
                            f"beyond its {len(b)}")
        raw = table[at + 8:at + 8 + size * n] if inline else b[start:start + size * n]
        vals = struct.unpack(end + code * n, raw)
        if kind in (5, 10):                       # rationals: numerator / denominator (0: unknown)
            vals = tuple(a / c if c != 0 else math.nan for a, c in zip(vals[::2], vals[1::2]))
        out[tag] = (kind, vals)
    return out


def _ints(field: tuple | None) -> int | None:
    if field is None or field[0] not in (3, 4, 8, 9, 13):
        return None
    return int(field[1][0])


def _positive(field: tuple | None) -> float | None:
    """The field's first value when it is a finite number > 0 (EXIF writes 0 for "unknown")."""
    if field is None:
        return None
    return _positive_float(field[1][0])
