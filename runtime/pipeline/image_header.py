"""The pixel size an image file declares, read from its header without decoding it.

A few hundred bytes of a crafted file can declare 20000×20000 pixels; decoding it
would allocate gigabytes. ``declared_size`` reads the header of every format OpenCV's
wheel decodes but AVIF (PNG, JPEG, BMP, GIF, WebP, PNM, PAM, PFM, TIFF, Sun raster,
Radiance HDR, JPEG 2000) so the caller can refuse the file first — an AVIF's decoded size
is set by the AV1 sequence header inside its stream, which its boxes need not match (a
677-byte file whose boxes said 1×1 made dav1d allocate 219 MiB), so it is not probed; ``late_size`` reads the
whole file where a head does not say (a TIFF's IFD after the image data, where libtiff
writes it; a JPEG's frame header after large metadata segments; a PNM's size after long
comments; a JPEG 2000 codestream after other boxes). None means the
size cannot be known before decoding, and the caller refuses the file: OpenCV's own
limit (``OPENCV_IO_MAX_IMAGE_PIXELS``) is read once, when OpenCV is loaded, so setting it
later does nothing.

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
    for probe in (_png, _jpeg, _bmp, _gif, _webp, _pnm, tiff_size, _pam, _pfm, _sun, _hdr, _jpeg2000):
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


MAX_JPEG_SCANS = 500               # a progressive photo has ~10 scans (libjpeg-turbo's advice caps them at 500)
_SOS = re.compile(rb"\xff\xda")


def jpeg_scans_over(d, cap: int = MAX_JPEG_SCANS) -> bool:
    """Whether the JPEG bytes ``d`` (bytes or a buffer) hold more than ``cap`` scans. Each scan of a
    progressive JPEG is a pass over the whole image, so a small file repeating a tiny scan decodes for
    minutes; entropy-coded data stuffs every 0xFF, so each SOS marker found is a scan's (an embedded
    thumbnail's count too, a few)."""
    for n, _ in enumerate(_SOS.finditer(d), 1):
        if n > cap:
            return True
    return False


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
    return _width_height(d)


def _width_height(d) -> tuple[int, int] | None:
    """The first two numbers after a PNM or PFM magic, as OpenCV's reader finds them."""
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
        return tiff_size(d) or _jpeg(d) or _pnm(d) or _pam(d) or _pfm(d) or _hdr(d) or _jpeg2000(d)
    except JpegMarkersError:
        raise
    except (struct.error, ValueError):            # the file ends inside the frame header, too many boxes
        return None


def tiff_size(d: bytes | np.ndarray | memoryview) -> tuple[int, int] | None:
    """``(width, height)`` from a TIFF's (or BigTIFF's) first IFD, or None. ``d`` is the head or the whole
    file (bytes, or a uint8 array, of which only the IFD is read): libtiff writes the IFD after the image
    data, beyond any head."""
    head = bytes(d[:16])
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        big = False
    elif head[:4] in (b"II+\x00", b"MM\x00+") and len(head) == 16:
        big = True                                # BigTIFF: 64-bit offsets and counts, 20-byte entries
    else:
        return None
    end = "<" if head[:2] == b"II" else ">"
    offset_kind, count_kind, entry, value_at = ("Q", "Q", 20, 12) if big else ("I", "H", 12, 8)
    try:
        offset = struct.unpack(end + offset_kind, head[8:16] if big else head[4:8])[0]
        count_size = struct.calcsize(count_kind)
        count = struct.unpack(end + count_kind, bytes(d[offset:offset + count_size]))[0]
        count = min(count, 1 << 16)               # an IFD of more entries is no image's (libtiff's own cap)
        table = bytes(d[offset + count_size:offset + count_size + entry * count])     # one read of the entries
    except struct.error:                          # the file ends before its IFD
        return None
    found: dict[int, int] = {}
    sizes = {3: "H", 4: "I", 8: "h", 9: "i", 16: "Q", 17: "q"}   # (S)SHORT, (S)LONG, (S)LONG8
    for k in range(min(count, len(table) // entry)):  # first IFD: ImageWidth (256), ImageLength (257)
        item = table[entry * k:entry * k + entry]
        tag, kind = struct.unpack(end + "HH", item[:4])
        if tag in (256, 257):
            if kind not in sizes:                 # a size in a type libtiff may read but we do not: refuse
                return None
            size = struct.calcsize(sizes[kind])
            value = abs(struct.unpack(end + sizes[kind], item[value_at:value_at + size])[0])
            found[tag] = max(found.get(tag, 0), value)       # a repeated tag cannot hide the larger size
    if 256 in found and 257 in found:
        return found[256], found[257]
    return None


# PAM: every whitespace-separated token before the ENDHDR line that starts with WIDTH or HEIGHT counts, in
# any case and in comments too, with its value read both from the token's own rest and from the next token
# (OpenCV compares names with strncmp, so "WIDTH\0" is WIDTH, and takes \v, \f or a newline before the
# value): the largest wins, so no repeated field, suffix, comment or separator can hide a size. The header
# ends at the first line that starts with ENDHDR, where OpenCV's reader (line by line) ends it too.
_PAM_NAMES = (b"WIDTH", b"HEIGHT")
_FIRST_NUMBER = re.compile(rb"\d+")
_PAM_END = re.compile(rb"(?m)^[ \t]*ENDHDR(?=\s)")
_HEADER_LINES = 1 << 16          # PAM and HDR text headers must end within this (real ones are ~100 bytes)


def _digits(token: bytes) -> int:
    """A decimal token as a size, capped where no real size is (OpenCV refuses it anyway)."""
    token = token.lstrip(b"0") or b"0"
    return int(token) if len(token) <= _PNM_DIGITS else 10 ** _PNM_DIGITS


def _pam(d) -> tuple[int, int] | None:
    """PAM (``P7``): the largest WIDTH and HEIGHT before ENDHDR, which must come within the head."""
    if bytes(d[:2]) != b"P7" or not bytes(d[2:3]).isspace():
        return None
    head = bytes(d[:_HEADER_LINES])
    end = _PAM_END.search(head)
    if end is None:
        return None
    fields: dict[bytes, int] = {}
    tokens = head[:end.start()].split()
    for k, token in enumerate(tokens):
        name = next((n for n in _PAM_NAMES if token[:len(n)].upper() == n), None)
        if name is None:
            continue
        values = [token[len(name):]] + tokens[k + 1:k + 2]
        for value in values:
            if found := _FIRST_NUMBER.search(value):
                fields[name] = max(fields.get(name, 0), _digits(found.group()))
    return (fields[b"WIDTH"], fields[b"HEIGHT"]) if len(fields) == 2 else None


_PFM_SIZE = re.compile(rb"\s*(\S+)\s+(\S+)")
_ATOI = re.compile(rb"\+?(\d+)")
_PFM_TOKEN = 2048                 # OpenCV's read_number takes at most this many bytes, the rest is the next number


def _pfm(d) -> tuple[int, int] | None:
    """PFM (``PF`` colour, ``Pf`` gray): OpenCV reads the two tokens after the magic up to whitespace as
    ``atoi`` does (``2500x1`` is 2500; no comments), so the probe does too."""
    head = bytes(d[:_HEADER_LINES])
    if len(head) < 3 or head[:2] not in (b"PF", b"Pf") or not head[2:3].isspace():
        return None
    found = _PFM_SIZE.match(head, 2)
    if found is None:
        return None
    first, second = found.groups()
    # A first token longer than OpenCV's buffer: its rest is read as the height. Both readings bound it.
    heights = [second] + ([first[_PFM_TOKEN:]] if len(first) > _PFM_TOKEN else [])
    width, height = _ATOI.match(first[:_PFM_TOKEN]), [_ATOI.match(h[:_PFM_TOKEN]) for h in heights]
    if width is None or not any(height):
        return None                               # atoi gives 0 or less: OpenCV refuses it, and so do we
    return _digits(width.group(1)), max(_digits(h.group(1)) for h in height if h)


def _sun(d) -> tuple[int, int] | None:
    """Sun raster: magic, then width and height, 32-bit big-endian."""
    if bytes(d[:4]) != b"\x59\xa6\x6a\x95":
        return None
    return struct.unpack(">II", bytes(d[4:12]))


_HDR_SIZE = re.compile(rb"\n\n([-+][XY]) (\d{1,12}) ([-+][XY]) (\d{1,12})")


def _hdr(d) -> tuple[int, int] | None:
    """Radiance HDR (``#?RADIANCE``, ``#?RGBE``): the resolution line after the header's blank line."""
    if bytes(d[:2]) != b"#?":
        return None
    head = bytes(d[:_HEADER_LINES])
    found = _HDR_SIZE.match(head, head.find(b"\n\n")) if b"\n\n" in head else None
    if found is None:
        return None
    first, second = int(found.group(2)), int(found.group(4))
    return (second, first) if found.group(1)[1:] == b"Y" else (first, second)


_JP2_SIGNATURE = b"\x00\x00\x00\x0cjP  \r\n\x87\n"
MAX_BOXES = 1 << 12              # boxes walked in all of a JPEG 2000 file before giving up (real ones: ~10)


class _Budget:
    """Boxes left to walk in one file, across every level (a crafted nest of empty boxes stops early)."""

    def __init__(self) -> None:
        self.left = MAX_BOXES

    def spend(self) -> None:
        self.left -= 1
        if self.left < 0:
            raise ValueError("too many boxes")


def _boxes(d, start: int, end: int, budget: _Budget) -> Iterator[tuple[bytes, int, int]]:
    """``(type, content start, content end)`` of the ISO/JPEG 2000 boxes in ``d[start:end]``; a box that
    runs past ``end`` is cut to it (its reader then finds what it needs, or not)."""
    at = start
    while at + 8 <= end:
        budget.spend()
        size, kind = struct.unpack(">I4s", bytes(d[at:at + 8]))
        body = at + 8
        if size == 1:                             # a 64-bit size follows the type
            size = struct.unpack(">Q", bytes(d[at + 8:at + 16]))[0]
            body = at + 16
        elif size == 0:                           # to the end of the enclosing box
            size = end - at
        if size < body - at:
            return
        yield kind, body, min(at + size, end)
        at += size


def _palette_channels(d, start: int, end: int, budget: _Budget) -> int:
    """The channels a JP2 header box's palette (``pclr``: entries u16, channels u8) creates, 0 without one."""
    for kind, body, stop in _boxes(d, start, end, budget):
        if kind == b"pclr" and stop - body >= 3:
            return bytes(d[body + 2:body + 3])[0]
    return 0


def _jpeg2000(d) -> tuple[int, int] | None:
    """JPEG 2000, a bare codestream or a JP2 file's ``jp2c`` box: the SIZ marker's image area (what
    OpenJPEG allocates), not the JP2 header box, which a crafted file may set apart from it."""
    if bytes(d[:4]) == b"\xff\x4f\xff\x51":
        at = 0
    elif bytes(d[:12]) == _JP2_SIGNATURE:
        budget, at = _Budget(), None
        for kind, body, stop in _boxes(d, 0, len(d), budget):
            if kind == b"jp2h" and _palette_channels(d, body, stop, budget) > 4:
                return None                       # a palette makes every channel a full-size component
            if kind == b"jp2c":
                at = body
                break
        if at is None or bytes(d[at:at + 4]) != b"\xff\x4f\xff\x51":
            return None
    else:
        return None
    xsiz, ysiz, xo, yo = struct.unpack(">IIII", bytes(d[at + 8:at + 24]))
    components = struct.unpack(">H", bytes(d[at + 40:at + 42]))[0]
    if xsiz <= xo or ysiz <= yo or not 1 <= components <= 4:
        return None                               # OpenJPEG holds every component (up to 16384) at full size
    return xsiz - xo, ysiz - yo
