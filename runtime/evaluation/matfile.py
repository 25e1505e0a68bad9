"""A dataset's MATLAB annotation files, read as untrusted input: scipy's reader, behind a structure check.

scipy's ``loadmat`` trusts its input: it indexes a table by a data type the file names (a segfault for an
unknown one), recurses into cells as deep as they nest (a stack overflow), allocates what a header declares
(gigabytes from a 200-byte file) and inflates compressed elements without bound. So before scipy sees a
file, ``_check_file`` walks its MAT v5 structure and refuses anything outside what annotation files hold:
the standard header, top-level matrices (compressed or not) whose array flags, dimensions and name are
well formed, and — for the variables asked for — real numeric or char matrices, or a cell of them, of at
most ``MAX_ELEMENTS`` elements, whose data is exactly as long as the dimensions say and fills each element
to its end (scipy reads a cell's elements one after another, not by their sizes). The file is read once
(at most ``MAX_BYTES``, inflated at most ``MAX_INFLATED``) and scipy reads those same bytes, then
``numbers``/``strings`` check what a variable holds. Every refusal is a ``DatasetError`` naming the file
and the cause.
"""
from __future__ import annotations

import io
import math
import struct
import zlib
from pathlib import Path

import numpy as np

from runtime.errors import DatasetError

MAX_BYTES = 1 << 20                 # the York Urban DB's files are under 10 KB
MAX_INFLATED = 1 << 22              # bytes that a file's compressed elements may inflate to, in all
MAX_ELEMENTS = 1 << 16              # of a variable asked for (a 3×3 matrix, 102 names, two index lists)
MAX_DIMS = 4                        # of a variable asked for; any other may have scipy's 32
_SCIPY_MAX_DIMS = 32
_HEADER = 128                       # text, subsystem offset, version 0x0100, endian indicator "IM"/"MI"
_MATRIX, _COMPRESSED = 14, 15       # miMATRIX, miCOMPRESSED
_INT8, _INT32, _UINT32 = 1, 5, 6
_ITEM_BYTES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8, 16: 1, 17: 2, 18: 4}
_NUMERIC_DATA = frozenset({1, 2, 3, 4, 5, 6, 7, 9, 12, 13})   # miINT8 … miUINT64: a numeric class's storage
_CHAR_DATA = frozenset({1, 2, 4, 16, 17, 18})                  # bytes, miUINT16 (MATLAB), miUTF8/16/32
_CELL, _CHAR, _OPAQUE = 1, 4, 17
_NUMERIC_CLASSES = frozenset(range(6, 16))                     # mxDOUBLE … mxUINT64
_CLASS_NAMES = {2: "a struct", 3: "an object", 5: "a sparse matrix", 16: "a function handle", 17: "an opaque object"}
_COMPLEX = 0x0800


def load(path: Path, names: tuple[str, ...]) -> dict[str, object]:
    """The variables ``names`` of the MATLAB file ``path`` that it holds (scipy's values, checked for their
    structure; ``numbers``/``strings`` check their values)."""
    if not path.is_file():
        raise DatasetError(f"{path} not found; --root must be the YorkUrbanDB folder as distributed.")
    with open(path, "rb") as fh:
        data = fh.read(MAX_BYTES + 1)               # read once: scipy reads these bytes, not the path again
    if len(data) > MAX_BYTES:
        raise DatasetError(f"{path} is larger than an annotation file's {MAX_BYTES} bytes; refused.")
    return from_bytes(data, path, names)


def from_bytes(data: bytes, path: Path, names: tuple[str, ...]) -> dict[str, object]:
    """``load`` of a file's bytes ``data`` (``path`` names it in errors)."""
    try:
        from scipy.io import loadmat
    except ImportError:
        raise DatasetError("reading the York Urban DB's .mat files needs scipy: pip install 'sofi-edge[eval]' "
                           "(scipy==1.17.1).") from None
    _check_file(data, path, frozenset(names))
    try:
        mat = loadmat(io.BytesIO(data), variable_names=list(names))
    except Exception as exc:                            # scipy raises several unrelated types on bad files
        raise DatasetError(f"{path} is not a readable MATLAB file ({' '.join(str(exc).split())[:200]}).") from None
    return {name: mat[name] for name in names if name in mat}


class _Refused(Exception):
    """The structure check's cause, which ``_check_file`` names with the file."""


def _check_file(data: bytes, path: Path, wanted: frozenset[str]) -> None:
    """Refuse a file that is not a MAT v5 file of the structure annotation files have (module docstring)."""
    if len(data) < _HEADER or data[126:128] not in (b"IM", b"MI") or 0 in data[:4]:   # scipy: a 0 there is v4
        raise DatasetError(f"{path} is not a readable MATLAB file (no MAT v5 header; v4 and v7.3 files are "
                           "not read).")
    end = "<" if data[126:128] == b"IM" else ">"
    version = struct.unpack(end + "H", data[124:126])[0]
    if version != 0x0100:
        raise DatasetError(f"{path} is not a readable MATLAB file (MAT version 0x{version:04x}, not 0x0100).")
    walk = _Walk(end)
    try:
        at = _HEADER
        while at < len(data):
            kind, count, start, _ = walk.tag(data, at, len(data))
            if count == 0:
                raise _Refused(f"an empty top-level element at byte {at}")
            if kind == _COMPRESSED:
                inner = walk.inflate(data[start:start + count])
                inner_kind, inner_count, inner_start, _ = walk.tag(inner, 0, len(inner))
                if inner_kind != _MATRIX or inner_start + inner_count != len(inner):
                    raise _Refused(f"the compressed element at byte {at} holds no single matrix")
                walk.matrix(inner, inner_start, len(inner), wanted, depth=0)
            elif kind == _MATRIX:
                walk.matrix(data, start, start + count, wanted, depth=0)
            else:
                raise _Refused(f"a top-level element of type {kind} at byte {at}, not a matrix")
            at = start + count                      # as scipy steps: the count covers any padding
    except _Refused as why:
        raise DatasetError(f"{path} is refused: {why}.") from None


class _Walk:
    """The MAT v5 element walk of one file (byte order ``end``), counting what it inflates."""

    def __init__(self, end: str) -> None:
        self.end, self.inflated = end, 0

    def tag(self, buf: bytes, at: int, stop: int) -> tuple[int, int, int, int]:
        """``(type, byte count, data start, next element)`` of the element at ``at``, inside ``[at, stop)``."""
        if at + 8 > stop:
            raise _Refused(f"an element's tag at byte {at} is cut short")
        kind, count = struct.unpack(self.end + "II", buf[at:at + 8])
        if kind >> 16:                              # a small element: up to 4 bytes of data in its tag
            count, kind = kind >> 16, kind & 0xFFFF
            if count > 4:
                raise _Refused(f"a small element at byte {at} declares {count} bytes")
            return kind, count, at + 4, at + 8
        if count > stop - at - 8:
            raise _Refused(f"an element at byte {at} declares {count} bytes, beyond its container")
        return kind, count, at + 8, at + 8 + count + (-count % 8)

    def inflate(self, stream: bytes) -> bytes:
        out = zlib.decompressobj()
        try:
            inner = out.decompress(stream, MAX_INFLATED - self.inflated + 1)
        except zlib.error as exc:
            raise _Refused(f"a compressed element does not inflate ({exc})") from None
        self.inflated += len(inner)
        if self.inflated > MAX_INFLATED:
            raise _Refused(f"its compressed data inflate to more than {MAX_INFLATED} bytes (an annotation "
                           "file holds a few KB)")
        return inner

    def matrix(self, buf: bytes, start: int, stop: int, wanted: frozenset[str] | None, depth: int) -> None:
        """Check the matrix whose content is ``buf[start:stop]``: its header always; its data when it is
        wanted (``wanted`` None: a cell's element, always), which must then end exactly at ``stop``."""
        if start == stop:
            return                                  # an empty matrix (an empty cell element)
        kind, count, at, nxt = self.tag(buf, start, stop)
        if kind not in (_UINT32, _INT32) or count != 8:
            raise _Refused(f"a matrix at byte {start} has no array flags")
        flags = struct.unpack(self.end + "I", buf[at:at + 4])[0]
        cls = flags & 0xFF
        if cls == _OPAQUE:                          # MATLAB's objects (strings, tables…): a name, no dimensions
            kind, count, at, nxt = self.tag(buf, nxt, stop)
            if kind != _INT8 or wanted is None or buf[at:at + count].decode("latin-1") in wanted:
                raise _Refused(f"a matrix at byte {start} is an opaque object")
            return                                  # another variable: scipy steps over it
        kind, count, at, nxt = self.tag(buf, nxt, stop)
        if kind != _INT32 or count % 4 or not 2 * 4 <= count <= _SCIPY_MAX_DIMS * 4:
            raise _Refused(f"a matrix at byte {start} has no valid dimensions (2 to {_SCIPY_MAX_DIMS} int32s)")
        dims = struct.unpack(self.end + "i" * (count // 4), buf[at:at + count])
        kind, count, at, nxt = self.tag(buf, nxt, stop)
        if kind not in (_INT8, 2) or count > 255:
            raise _Refused(f"a matrix at byte {start} has no valid name")
        name = buf[at:at + count].decode("latin-1")
        if wanted is not None and name not in wanted:
            return                                  # scipy reads only its header and steps over it
        what = f"{name!r}" if wanted is not None else f"a cell's element at byte {start}"
        if len(dims) > MAX_DIMS:
            raise _Refused(f"{what} has {len(dims)} dimensions (at most {MAX_DIMS} are read)")
        if min(dims) < 0 or math.prod(dims) > MAX_ELEMENTS:
            raise _Refused(f"{what} declares dimensions {dims} (at most {MAX_ELEMENTS} elements are read)")
        elements = math.prod(dims)
        if cls == _CELL:
            if depth > 0:
                raise _Refused(f"{what} is a cell within a cell")
            for _ in range(elements):
                kind, count, at, nxt = self.tag(buf, nxt, stop)
                if kind != _MATRIX:
                    raise _Refused(f"a cell element of {what} is of type {kind}, not a matrix")
                self.matrix(buf, at, at + count, None, depth + 1)
        elif cls == _CHAR or cls in _NUMERIC_CLASSES:
            if flags & _COMPLEX:
                raise _Refused(f"{what} holds complex numbers")
            # A data element always follows, an empty one too: scipy reads one, and takes whatever tag is
            # there for its type (the next element's, if the file left it out).
            kind, count, at, nxt = self.tag(buf, nxt, stop)
            allowed = _CHAR_DATA if cls == _CHAR else _NUMERIC_DATA
            if kind not in allowed:
                raise _Refused(f"{what} stores its data as type {kind}, which this class does not use")
            size = _ITEM_BYTES[kind]
            fits = (elements <= count <= 4 * elements) if kind == 16 else count == elements * size
            if not fits:
                raise _Refused(f"{what} holds {count} bytes of data for {elements} elements")
        else:
            raise _Refused(f"{what} is {_CLASS_NAMES.get(cls, f'of class {cls}')}")
        if nxt != stop:
            raise _Refused(f"{what} does not end where its size says (byte {nxt}, not {stop})")


def numbers(mat: dict, key: str, shape: tuple[int, ...] | None, path: Path) -> np.ndarray:
    """Variable ``key`` as finite float64 numbers: of ``shape``, when given — a vector (one axis) in any
    orientation, a matrix exactly (a flattened one would be read in the wrong order: MATLAB's is by column)."""
    if key not in mat:
        raise DatasetError(f"{path} has no variable {key!r}; is this the York Urban DB layout?")
    arr = np.asarray(mat[key])
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"{path}: {key!r} holds {_kind(arr)}, not real numbers.")
    arr = arr.astype(np.float64)
    if shape is not None:
        if arr.size != int(np.prod(shape)) or (len(shape) > 1 and arr.shape != shape):
            raise DatasetError(f"{path}: {key!r} has shape {arr.shape}, expected {shape}.")
        arr = arr.reshape(shape)
    if not np.isfinite(arr).all():
        raise DatasetError(f"{path}: {key!r} holds non-finite values.")
    return arr


def strings(mat: dict, key: str, path: Path) -> list[str]:
    """Variable ``key``, a cell array of strings (or one char matrix, a row each), as a list of str."""
    if key not in mat:
        raise DatasetError(f"{path} has no variable {key!r}.")
    arr = np.asarray(mat[key])
    if arr.dtype.kind == "U":
        return [str(s) for s in arr.ravel()]
    if arr.dtype != object:
        raise DatasetError(f"{path}: {key!r} holds {_kind(arr)}, not strings.")
    out = []
    for k, cell in enumerate(arr.ravel()):
        value = np.asarray(cell)
        if value.dtype.kind != "U" or value.size != 1:
            raise DatasetError(f"{path}: entry {k + 1} of {key!r} holds {_kind(value)}, not one string.")
        out.append(str(value.ravel()[0]))
    return out


def _kind(arr: np.ndarray) -> str:
    if arr.dtype.kind == "U":
        return "text"
    if arr.dtype.kind == "c":
        return "complex numbers"
    if arr.dtype == object:
        return "cells or structs"
    if arr.dtype.names:
        return "a struct"
    if arr.size == 0:
        return "nothing"
    return f"{arr.dtype} values"
