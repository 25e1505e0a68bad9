"""The pixel size an image file declares, read from its header without decoding it.

A few hundred bytes of a crafted file can declare 20000×20000 pixels; decoding it
would allocate gigabytes. ``declared_size`` reads the header of the formats OpenCV
decodes most often (PNG, JPEG, BMP, GIF, WebP, PNM, TIFF) so the caller can refuse
the file first; ``late_size`` reads the whole file where a head does not say (a TIFF's
IFD after the image data, where libtiff writes it; a JPEG's frame header after large
metadata segments; a PNM's size after long comments). For other formats it returns None and OpenCV's own limit
(``OPENCV_IO_MAX_IMAGE_PIXELS``, set by ``runtime.pipeline.image``) applies.

A JPEG's segments are walked as libjpeg walks them (bytes between segments skipped),
so a file cannot hide its frame header from the probe and not from the decoder.
"""
from __future__ import annotations

import re
import struct
from typing import Iterator

import numpy as np

_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})


def declared_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from the header of ``data``, or None when the format is not probed here
    or the header is too short to say (the decoder then rejects the file itself)."""
    for probe in (_png, _jpeg, _bmp, _gif, _webp, _pnm, tiff_size):
        try:
            size = probe(data)
        except (struct.error, IndexError, ValueError):
            return None
        if size is not None:
            return size
    return None


def _png(d: bytes) -> tuple[int, int] | None:
    if not d.startswith(b"\x89PNG\r\n\x1a\n"):
        return None
    return struct.unpack(">II", d[16:24])        # IHDR is the first chunk: width, height


MAX_JPEG_MARKERS = 1 << 16       # markers walked before a JPEG's scan: real files have a few dozen
_MARKER = re.compile(rb"\xff[^\x00\xff]")   # 0xFF and a code (0xFF00 is a stuffed byte, 0xFFFF fill)
_PARAMETERLESS = frozenset({0x01, 0xD8, *range(0xD0, 0xD8)})   # TEM, SOI, RST0–7: no length follows


class JpegMarkersError(ValueError):
    """A JPEG declares more than ``MAX_JPEG_MARKERS`` markers before its scan (no photo has so many)."""


def _next_marker(d, i: int) -> tuple[int, bytes] | None:
    """Offset of the next marker at or after ``i`` and up to 4 bytes from it, skipping extraneous and fill
    bytes as libjpeg's ``next_marker`` does; None when the bytes end first."""
    step = 16                                 # a marker is usually right here: read a little, then more
    while True:
        block = bytes(d[i:i + step])
        if len(block) < 2:
            return None
        found = _MARKER.search(block)
        if found is not None:
            at = found.start()
            head = block[at:at + 4] if at + 4 <= len(block) else bytes(d[i + at:i + at + 4])
            return i + at, head
        i += len(block) - 1                   # the last byte may be a marker's 0xFF
        step = min(step * 4, 1 << 16)         # gently: what a block holds past the marker is read again


def jpeg_segments(d) -> Iterator[tuple[int, int, int]]:
    """``(marker, offset, length)`` of each segment with a length in a JPEG's header, in order, as libjpeg
    finds them: ``d`` is the file's bytes from its SOI (bytes, a memoryview, or any view whose slices are
    bytes), read only at the segments' heads. It ends at the scan (SOS, yielded last: its entropy-coded data
    is not walked), at EOI, or where the bytes end; ``length`` is the declared one, which the caller checks.
    More than ``MAX_JPEG_MARKERS`` markers: ``JpegMarkersError``."""
    i, markers = 2, 0
    while (found := _next_marker(d, i)) is not None:
        i, head = found
        markers += 1
        if markers > MAX_JPEG_MARKERS:
            raise JpegMarkersError(f"more than {MAX_JPEG_MARKERS} markers before the image data")
        marker = head[1]
        if marker == 0xD9:                        # EOI: the file has no image
            return
        if marker in _PARAMETERLESS:
            i += 2
            continue
        if len(head) < 4:
            return
        length = struct.unpack(">H", head[2:4])[0]
        yield marker, i, length
        if marker == 0xDA:                        # the scan
            return
        i += 2 + max(length, 2)                   # libjpeg skips a length below 2 as if it were 2


def _jpeg(d) -> tuple[int, int] | None:
    if bytes(d[:2]) != b"\xff\xd8":
        return None
    for marker, i, _ in jpeg_segments(d):
        if marker in _JPEG_SOF:                   # the first frame header is the one libjpeg decodes
            height, width = struct.unpack(">HH", bytes(d[i + 5:i + 9]))
            return width, height
        if marker == 0xDA:                        # scan data before any frame header: malformed
            return None
    return None


def _bmp(d: bytes) -> tuple[int, int] | None:
    if not d.startswith(b"BM") or len(d) < 26:
        return None
    header = struct.unpack("<I", d[14:18])[0]
    if header == 12:                              # OS/2 BITMAPCOREHEADER: 16-bit sizes
        return struct.unpack("<HH", d[18:22])
    width, height = struct.unpack("<ii", d[18:26])
    return abs(width), abs(height)               # negative height: top-down rows


def _gif(d: bytes) -> tuple[int, int] | None:
    if not d.startswith((b"GIF87a", b"GIF89a")):
        return None
    return struct.unpack("<HH", d[6:10])


def _webp(d: bytes) -> tuple[int, int] | None:
    if not (d.startswith(b"RIFF") and d[8:12] == b"WEBP"):
        return None
    kind = d[12:16]
    if kind == b"VP8 ":                           # lossy: 14-bit sizes after the start code
        w, h = struct.unpack("<HH", d[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if kind == b"VP8L":                           # lossless: 14-bit sizes minus one, packed
        bits = struct.unpack("<I", d[21:25])[0]
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if kind == b"VP8X":                           # extended: 24-bit canvas sizes minus one
        return int.from_bytes(d[24:27], "little") + 1, int.from_bytes(d[27:30], "little") + 1
    return None


# A PNM header's number as OpenCV's reader finds it: after whitespace and comments ("#" to the line's end), of
# any length; its end must be seen (a digit cut by the head's end would read as a smaller number).
_PNM_NUMBER = re.compile(rb"(?>\s+|#[^\n\r]*[\n\r])*+(\d+)(?=\D)")   # atomic: linear on any input
_PNM_DIGITS = 9                                   # more is no real size (OpenCV refuses it): read as 10**9


def _pnm(d) -> tuple[int, int] | None:
    head = bytes(d[:3])
    if len(head) < 3 or head[0:1] != b"P" or head[1:2] not in b"123456" or not head[2:3].isspace():
        return None
    at, fields = 2, []
    while len(fields) < 2:
        found = _PNM_NUMBER.match(d, at)
        if found is None:
            return None
        token = found.group(1).lstrip(b"0") or b"0"
        fields.append(int(token) if len(token) <= _PNM_DIGITS else 10 ** _PNM_DIGITS)
        at = found.end() + 1                      # OpenCV takes the byte after a number with it (even a "#")
    return fields[0], fields[1]


def late_size(d: bytes | memoryview) -> tuple[int, int] | None:
    """``(width, height)`` from a whole file whose head did not say: a TIFF's first IFD, a JPEG's frame
    header or a PNM's size after long comments, wherever they lie, else None. A JPEG with more than
    ``MAX_JPEG_MARKERS`` markers before its scan raises ``JpegMarkersError`` (the decoder would still read
    it; the limit could not be held)."""
    try:
        return tiff_size(d) or _jpeg(d) or _pnm(d)
    except struct.error:                          # the file ends inside the frame header
        return None


def tiff_size(d: bytes | np.ndarray | memoryview) -> tuple[int, int] | None:
    """``(width, height)`` from a TIFF's first IFD, or None. ``d`` is the head or the whole file (bytes, or
    a uint8 array, of which only the IFD is read): libtiff writes the IFD after the image data, beyond any
    head."""
    head = bytes(d[:8])
    if head[:4] == b"II*\x00":
        end = "<"
    elif head[:4] == b"MM\x00*":
        end = ">"
    else:
        return None
    try:
        offset = struct.unpack(end + "I", head[4:8])[0]
        count = struct.unpack(end + "H", bytes(d[offset:offset + 2]))[0]
        table = bytes(d[offset + 2:offset + 2 + 12 * count])      # one read of the entries
    except struct.error:                          # the file ends before its IFD
        return None
    found: dict[int, int] = {}
    for k in range(min(count, len(table) // 12)):  # first IFD: ImageWidth (256), ImageLength (257)
        entry = table[12 * k:12 * k + 12]
        tag, kind = struct.unpack(end + "HH", entry[:4])
        if tag in (256, 257):
            found[tag] = struct.unpack(end + ("H" if kind == 3 else "I"), entry[8:10 if kind == 3 else 12])[0]
            if len(found) == 2:
                break
    if 256 in found and 257 in found:
        return found[256], found[257]
    return None
