"""An ONNX file's ``metadata_props`` in file order, read from its protobuf without the onnx package.

onnxruntime hands the runtime a map (the last of two equal keys wins) and OpenVINO its
``rt_info`` (the first wins), so a file that repeats a ``sofi_edge.*`` key would be read
one way by one engine and the other way by the other. Reading the entries as the file
holds them lets both refuse it alike. Only the top-level fields of ``ModelProto`` are
walked; the graph (field 7) and everything else are skipped by their declared length,
so a model of any size costs a few reads.
"""
from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

METADATA_PROPS = 14               # ModelProto.metadata_props: repeated StringStringEntryProto
MAX_ENTRY_BYTES = 1 << 20         # an entry is a key and a value; the schema holds ours to 64 KiB
MAX_ENTRIES = 4096
_VARINT, _FIXED64, _LEN, _FIXED32 = 0, 1, 2, 5


def _varint(f: BinaryIO) -> int | None:
    """A base-128 varint, or None at the end of the file or when it runs past 10 bytes."""
    value = 0
    for shift in range(0, 70, 7):
        byte = f.read(1)
        if not byte:
            return None
        value |= (byte[0] & 0x7F) << shift
        if byte[0] < 0x80:
            return value
    return None


def _entry(data: bytes) -> tuple[str, str] | None:
    """(key, value) of one StringStringEntryProto (unknown fields skipped, the last of a repeated one kept, as
    protobuf reads it); None when it is not one, or its key or value is not UTF-8 (no sofi_edge key then)."""
    fields: dict[int, bytes] = {}
    at = 0
    while at < len(data):
        tag, at = _varint_in(data, at)
        if tag is None:
            return None
        wire = tag & 7
        if wire == _VARINT:
            value, at = _varint_in(data, at)
            if value is None:
                return None
        elif wire in (_FIXED64, _FIXED32):
            at += 8 if wire == _FIXED64 else 4
        elif wire == _LEN:
            size, at = _varint_in(data, at)
            if size is None:
                return None
            if tag >> 3 in (1, 2):
                fields[tag >> 3] = data[at:at + size]
            at += size
        else:
            return None
        if at > len(data):
            return None
    try:
        return fields.get(1, b"").decode("utf-8"), fields.get(2, b"").decode("utf-8")
    except UnicodeDecodeError:
        return None


def _varint_in(data: bytes, at: int) -> tuple[int | None, int]:
    value = 0
    for shift in range(0, 70, 7):
        if at >= len(data):
            return None, at
        byte = data[at]
        at += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, at
    return None, at


def read_metadata_props(path: str | Path) -> list[tuple[str, str]]:
    """The ``(key, value)`` entries of ``path``'s metadata_props, in file order. A file this walk cannot
    follow (not a protobuf, a group field, a length past its end) gives the entries read up to there:
    onnxruntime and OpenVINO parse the file themselves and refuse what is malformed."""
    entries: list[tuple[str, str]] = []
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        f.seek(0)
        while len(entries) < MAX_ENTRIES:
            tag = _varint(f)
            if tag is None:
                break
            wire = tag & 7
            if wire == _VARINT:
                if _varint(f) is None:
                    break
            elif wire in (_FIXED64, _FIXED32):
                f.seek(8 if wire == _FIXED64 else 4, 1)
            elif wire == _LEN:
                length = _varint(f)
                if length is None or f.tell() + length > size:
                    break
                if tag >> 3 == METADATA_PROPS and length <= MAX_ENTRY_BYTES:
                    entry = _entry(f.read(length))
                    if entry is not None:
                        entries.append(entry)
                else:
                    f.seek(length, 1)
            else:                                   # groups (wire types 3, 4): not in ModelProto
                break
    return entries
