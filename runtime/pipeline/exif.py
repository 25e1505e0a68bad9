"""The focal length a photo's EXIF records, read from the file's first bytes (numbers only, nothing decoded).

Phones and most cameras write the 35 mm-equivalent focal (``FocalLengthIn35mmFilm``); many compacts write
the true focal and the sensor's pixel density instead (``FocalLength``, ``FocalPlaneXResolution``). Either
gives the focal in pixels to about 10 % — a prior for the classical calibrator, not a calibration
(digital zoom, crops and a body's rounding move it). Read from JPEG (APP1 ``Exif``), PNG (``eXIf``) and
WebP (``EXIF``) files; the EXIF block is a small TIFF structure of which only IFD0 and its Exif IFD are
visited (no chains, so no loops), each offset checked against the block.

A block that is malformed is reported (``ExifError``, naming the cause); the calibrator then ignores it and
says so in the result: metadata never costs a photo its calibration.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path

from runtime.errors import SofiEdgeError

HEAD_BYTES = 1 << 18               # where the EXIF block lies in a camera's file (APP1 is at most 64 KiB)
FRAME_35MM_DIAGONAL = math.hypot(36.0, 24.0)   # mm: the 35 mm-equivalent focal is relative to this diagonal
MAX_ENTRIES = 1024                 # entries of one IFD; real ones hold tens
_EXIF_IFD, _ORIENTATION = 0x8769, 0x0112
_FOCAL_35, _FOCAL, _PLANE_X, _PLANE_UNIT = 0xA405, 0x920A, 0xA20E, 0xA210
_PIXEL_X, _PIXEL_Y = 0xA002, 0xA003
_MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}   # FocalPlaneResolutionUnit: inch, cm, (mm, µm)
_TYPES = {3: "H", 4: "I", 5: "II", 8: "h", 9: "i", 10: "ii", 11: "f", 12: "d"}   # the numeric TIFF types:
# SHORT, LONG, RATIONAL, SSHORT, SLONG, SRATIONAL, FLOAT, DOUBLE (strings, bytes and the rest are not read)


class ExifError(SofiEdgeError):
    """A file's EXIF block is malformed (an offset outside it, an unknown byte order, …)."""


@dataclass(frozen=True)
class ExifFocal:
    """What an EXIF block says of the lens (None: the tag is absent or holds no usable number)."""

    focal_35mm: float | None = None          # mm, 35 mm-equivalent (FocalLengthIn35mmFilm)
    focal_mm: float | None = None            # mm, the lens's (FocalLength)
    plane_px_per_mm: float | None = None     # the sensor's pixels per mm at the recorded size (FocalPlaneXResolution)
    pixel_size: tuple[int, int] | None = None   # the recorded image's size (PixelX/YDimension)

    def focal_px(self, width: int, height: int) -> tuple[float | None, str]:
        """The focal in pixels of the decoded ``width`` × ``height`` image and how it was found — or None and
        why not. A recorded size whose aspect differs from the image's (either way round: a rotated photo
        keeps its EXIF size) means a crop, which changes the 35 mm equivalent: then nothing."""
        scale = 1.0
        if self.pixel_size is not None:
            pw, ph = self.pixel_size
            turned = (pw > ph) != (width > height) and pw != ph
            pw, ph = (ph, pw) if turned else (pw, ph)
            if abs(math.log((width / height) / (pw / ph))) > 0.01:
                return None, (f"EXIF records a {self.pixel_size[0]}x{self.pixel_size[1]} image and this one is "
                              f"{width}x{height}: cropped, so its focal is not the recorded one")
            scale = width / pw
        if self.focal_35mm is not None:
            focal, how = self.focal_35mm * math.hypot(width, height) / FRAME_35MM_DIAGONAL, \
                f"EXIF FocalLengthIn35mmFilm {self.focal_35mm:g} mm"
        elif self.focal_mm is not None and self.plane_px_per_mm is not None and self.pixel_size is not None:
            focal, how = self.focal_mm * self.plane_px_per_mm * scale, \
                f"EXIF FocalLength {self.focal_mm:g} mm at {self.plane_px_per_mm:g} px/mm"
        else:
            return None, "EXIF holds no focal (FocalLengthIn35mmFilm, or FocalLength with FocalPlaneXResolution)"
        return (focal, how) if math.isfinite(focal) else (None, f"{how} gives no finite focal")


def read_exif_focal(data: bytes) -> ExifFocal | None:
    """The lens fields of the EXIF block in ``data`` (a file's first bytes), or None when it has none.

    Raises ExifError for a block that is there but malformed."""
    block = _exif_block(data)
    return None if block is None else _parse_tiff(block)


def exif_focal_of_file(path: str | Path) -> ExifFocal | None:
    """``read_exif_focal`` of the first ``HEAD_BYTES`` of the file ``path`` (OSError as open() raises it)."""
    with open(path, "rb") as fh:
        return read_exif_focal(fh.read(HEAD_BYTES))


def exif_reading(image: str | Path | bytes) -> ExifFocal | ExifError | None:
    """The EXIF lens fields of a file (a path, or its first bytes), the ExifError of a malformed block (a
    value: the photo is calibrated all the same, and the result says why its EXIF was ignored), or None."""
    try:
        return read_exif_focal(image) if isinstance(image, bytes) else exif_focal_of_file(image)
    except ExifError as exc:
        return exc
    except OSError as exc:                            # the image itself was read: only its metadata is lost
        return ExifError(f"its EXIF could not be read ({exc})")


# --------------------------------------------------------------------------- containers

def _exif_block(d: bytes) -> bytes | None:
    """The TIFF-structured EXIF block of a JPEG, PNG or WebP file's head, or None."""
    if d.startswith(b"\xff\xd8"):
        return _jpeg(d)
    if d.startswith(b"\x89PNG\r\n\x1a\n"):
        return _png(d)
    if d.startswith(b"RIFF") and d[8:12] == b"WEBP":
        return _webp(d)
    return None


def _jpeg(d: bytes) -> bytes | None:
    i = 2
    while i + 4 <= len(d):
        if d[i] != 0xFF:
            return None
        marker = d[i + 1]
        if marker == 0xFF:                        # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:   # markers without a length
            i += 2
            continue
        if marker in (0xDA, 0xD9):                # the scan (or the end): no metadata after it
            return None
        length = struct.unpack(">H", d[i + 2:i + 4])[0]
        body = d[i + 4:i + 2 + length]
        if marker == 0xE1 and body.startswith(b"Exif\x00"):
            if length < 2 or i + 2 + length > len(d):
                raise ExifError(f"the JPEG's EXIF segment declares {length} bytes and is cut short")
            return body[6:]
        i += 2 + length
    return None


def _png(d: bytes) -> bytes | None:
    i = 8
    while i + 8 <= len(d):
        length, kind = struct.unpack(">I4s", d[i:i + 8])
        if kind == b"eXIf":
            if i + 8 + length > len(d):
                raise ExifError(f"the PNG's eXIf chunk declares {length} bytes and is cut short")
            return d[i + 8:i + 8 + length]
        if kind in (b"IDAT", b"IEND"):            # metadata comes before the image data
            return None
        i += 12 + length
    return None


def _webp(d: bytes) -> bytes | None:
    i = 12
    while i + 8 <= len(d):
        kind, length = struct.unpack("<4sI", d[i:i + 8])
        if kind == b"EXIF":
            if i + 8 + length > len(d):
                raise ExifError(f"the WebP's EXIF chunk declares {length} bytes and is cut short")
            body = d[i + 8:i + 8 + length]
            return body[6:] if body.startswith(b"Exif\x00\x00") else body
        i += 8 + length + (length & 1)            # chunks are padded to an even size
    return None


# --------------------------------------------------------------------------- the TIFF structure

def _parse_tiff(b: bytes) -> ExifFocal:
    if b[:4] == b"II*\x00":
        end = "<"
    elif b[:4] == b"MM\x00*":
        end = ">"
    else:
        raise ExifError(f"the EXIF block starts with {b[:4]!r}, not a TIFF header (II*\\0 or MM\\0*)")
    if len(b) < 8:
        raise ExifError(f"the EXIF block is {len(b)} bytes, shorter than its TIFF header")
    ifd0 = _ifd(b, end, struct.unpack(end + "I", b[4:8])[0], "IFD0")
    fields: dict[int, tuple] = {}
    if _EXIF_IFD in ifd0:
        pointer = _ints(ifd0[_EXIF_IFD])
        if pointer is None:
            raise ExifError("the EXIF block's ExifIFD pointer is not an offset")
        fields = _ifd(b, end, pointer, "Exif IFD")
    px, py = _ints(fields.get(_PIXEL_X)), _ints(fields.get(_PIXEL_Y))
    unit = _ints(fields.get(_PLANE_UNIT))
    plane = _positive(fields.get(_PLANE_X))
    mm_per_unit = _MM_PER_UNIT.get(2 if unit is None else unit)
    return ExifFocal(focal_35mm=_positive(fields.get(_FOCAL_35)), focal_mm=_positive(fields.get(_FOCAL)),
                     plane_px_per_mm=None if plane is None or mm_per_unit is None else plane / mm_per_unit,
                     pixel_size=(px, py) if px and py and px > 0 and py > 0 else None)


def _ifd(b: bytes, end: str, offset: int, what: str) -> dict[int, tuple]:
    """``{tag: (type, values)}`` of the IFD at ``offset`` (values of the numeric types only)."""
    if offset < 8 or offset + 2 > len(b):
        raise ExifError(f"the EXIF block's {what} offset {offset} lies outside its {len(b)} bytes")
    count = struct.unpack(end + "H", b[offset:offset + 2])[0]
    if count > MAX_ENTRIES or offset + 2 + 12 * count > len(b):
        raise ExifError(f"the EXIF block's {what} declares {count} entries, more than its {len(b)} bytes hold")
    out: dict[int, tuple] = {}
    for k in range(count):
        at = offset + 2 + 12 * k
        tag, kind, n = struct.unpack(end + "HHI", b[at:at + 8])
        code = _TYPES.get(kind)
        if code is None or n == 0 or n > 4:
            continue                              # not a number this module reads (strings, arrays, maker notes)
        size = struct.calcsize("<" + code)
        start = at + 8 if size * n <= 4 else struct.unpack(end + "I", b[at + 8:at + 12])[0]
        if start + size * n > len(b):
            raise ExifError(f"the EXIF block's {what} tag 0x{tag:04X} points at bytes {start}–{start + size * n}, "
                            f"beyond its {len(b)}")
        raw = b[start:start + size * n]
        vals = struct.unpack(end + code * n, raw)
        if kind in (5, 10):                       # rationals: numerator / denominator (0: unknown)
            vals = tuple(a / c if c != 0 else math.nan for a, c in zip(vals[::2], vals[1::2]))
        out[tag] = (kind, vals)
    return out


def _ints(field: tuple | None) -> int | None:
    if field is None or field[0] not in (3, 4, 8, 9):
        return None
    return int(field[1][0])


def _positive(field: tuple | None) -> float | None:
    """The field's first value when it is a finite number > 0 (EXIF writes 0 for "unknown")."""
    if field is None:
        return None
    v = float(field[1][0])
    return v if math.isfinite(v) and v > 0 else None
