"""A dataset's MATLAB annotation files, read as untrusted input (scipy's reader, fenced).

scipy's ``loadmat`` has no limits: a few hundred KB of zlib-compressed zeros in a MAT v5 file inflate to
gigabytes, and its values come back as whatever the file says (strings, cells, complex numbers). So a file
is refused when it is larger than ``MAX_BYTES`` or its compressed elements inflate beyond
``MAX_INFLATED`` (measured by streaming them through zlib, nothing kept), only the variables asked for are
loaded, and ``numbers``/``strings`` check what a variable holds. Every refusal is a ``DatasetError``
naming the file and the cause.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from runtime.errors import DatasetError

MAX_BYTES = 1 << 20                 # the York Urban DB's files are under 10 KB
MAX_INFLATED = 1 << 24              # bytes that a file's compressed elements may inflate to
_MAT5_HEADER = 128                  # text, subsystem offset, version, endian indicator
_COMPRESSED = 15                    # miCOMPRESSED: a zlib stream holding one element


def load(path: Path, names: tuple[str, ...]) -> dict[str, object]:
    """The variables ``names`` of the MATLAB file ``path`` that it holds (scipy's values, unchecked)."""
    try:
        from scipy.io import loadmat
    except ImportError:
        raise DatasetError("reading the York Urban DB's .mat files needs scipy: pip install 'sofi-edge[eval]' "
                           "(scipy==1.17.1).") from None
    if not path.is_file():
        raise DatasetError(f"{path} not found; --root must be the YorkUrbanDB folder as distributed.")
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise DatasetError(f"{path} is {size} bytes, more than an annotation file's {MAX_BYTES}; refused.")
    data = path.read_bytes()
    _check_inflated(data, path)
    try:
        mat = loadmat(str(path), variable_names=list(names))
    except Exception as exc:                            # scipy raises several unrelated types on bad files
        raise DatasetError(f"{path} is not a readable MATLAB file ({' '.join(str(exc).split())[:200]}).") from None
    return {name: mat[name] for name in names if name in mat}


def _check_inflated(data: bytes, path: Path) -> None:
    """Refuse a MAT v5 file whose compressed elements inflate beyond ``MAX_INFLATED`` bytes in all."""
    if len(data) < _MAT5_HEADER or data[126:128] not in (b"IM", b"MI"):
        return                                      # not v5 (v4 is never compressed): scipy judges it
    end = "<" if data[126:128] == b"IM" else ">"
    at, inflated = _MAT5_HEADER, 0
    while at + 8 <= len(data):
        kind, count = struct.unpack(end + "II", data[at:at + 8])
        if kind >> 16:                              # a small element: 4 bytes of data in the tag
            at += 8
            continue
        if kind == _COMPRESSED:
            stream = zlib.decompressobj()
            chunk = data[at + 8:at + 8 + count]
            try:
                while chunk and not stream.eof:
                    inflated += len(stream.decompress(chunk, 1 << 16))
                    if inflated > MAX_INFLATED:
                        raise DatasetError(f"{path}: its compressed data inflate to more than {MAX_INFLATED} "
                                           "bytes; refused (an annotation file holds a few KB).")
                    chunk = stream.unconsumed_tail
            except zlib.error:
                pass                                # a stream that does not inflate: scipy's to report
        at += 8 + count                             # as scipy steps: the count covers any padding


def numbers(mat: dict, key: str, shape: tuple[int, ...] | None, path: Path) -> np.ndarray:
    """Variable ``key`` as finite float64 numbers (of ``shape``'s size, reshaped to it, when given)."""
    if key not in mat:
        raise DatasetError(f"{path} has no variable {key!r}; is this the York Urban DB layout?")
    arr = np.asarray(mat[key])
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"{path}: {key!r} holds {_kind(arr)}, not real numbers.")
    arr = arr.astype(np.float64)
    if shape is not None:
        if arr.size != int(np.prod(shape)):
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
