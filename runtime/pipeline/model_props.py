"""An ONNX file's ``metadata_props`` in file order, read from its protobuf without the onnx package.

onnxruntime hands the runtime a map (the last of two equal keys wins) and OpenVINO its
``rt_info`` (the first wins), so a file that repeats a ``sofi_edge.*`` key would be read
one way by one engine and the other way by the other. Reading the entries as the file
holds them lets both refuse it alike. Only the top-level fields of ``ModelProto`` are
walked; the graph (field 7) and everything else are skipped by their declared length,
so a model of any size costs a few reads — and at most ``MAX_FIELDS`` fields are read (an
export has a few dozen; 10 M one-byte fields in front of a model took 18 s to walk).
"""
from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

from runtime.errors import ModelMetadataError

METADATA_PROPS = 14               # ModelProto.metadata_props: repeated StringStringEntryProto
MAX_TEXT_BYTES = 1 << 20          # a key or value kept (the schema holds ours to 64 KiB); longer ones are
                                  # kept as None: still counted, never read
MAX_GROUP_DEPTH = 128             # protobuf's own recursion limit is 100
MAX_FIELDS = 1 << 16              # fields read in all (top level, entries, groups)
_VARINT, _FIXED64, _LEN, _START, _END, _FIXED32 = 0, 1, 2, 3, 4, 5


class _Stop(Exception):
    """The bytes are no protobuf this walk can follow (the engines refuse such a file themselves)."""


class _TooMany(Exception):
    """More than ``MAX_FIELDS`` fields: no export has them, and walking them costs without bound."""


class _Reader:
    """Varints and fields of a file, read forward; lengths checked against the file's end."""

    def __init__(self, f: BinaryIO, end: int) -> None:
        self.f, self.end, self.fields = f, end, 0

    def tag(self) -> int:
        """A field's tag as protobuf's C++ parser (onnxruntime's) takes it: a varint cut to 32 bits. A tag
        written in 5 bytes with high bits set is the field it names there, not a field no one reads."""
        self.fields += 1
        if self.fields > MAX_FIELDS:
            raise _TooMany
        return self.varint() & 0xFFFFFFFF

    def varint(self) -> int:
        value = 0
        for shift in range(0, 70, 7):
            byte = self.f.read(1)
            if not byte:
                raise _Stop
            value |= (byte[0] & 0x7F) << shift
            if byte[0] < 0x80:
                return value
        raise _Stop

    def skip(self, wire: int, field: int, depth: int = 0) -> None:
        """Skip one field's value of wire type ``wire`` (a group up to its matching end tag)."""
        if wire == _VARINT:
            self.varint()
        elif wire in (_FIXED64, _FIXED32):
            self.seek(8 if wire == _FIXED64 else 4)
        elif wire == _LEN:
            self.seek(self.varint())
        elif wire == _START and depth < MAX_GROUP_DEPTH:
            while True:
                tag = self.tag()
                if tag & 7 == _END:
                    if tag >> 3 != field:
                        raise _Stop
                    return
                self.skip(tag & 7, tag >> 3, depth + 1)
        else:
            raise _Stop

    def seek(self, n: int) -> None:
        if self.f.tell() + n > self.end:
            raise _Stop
        self.f.seek(n, 1)

    def text(self, n: int) -> str | None:
        """``n`` bytes as UTF-8 text; None when longer than MAX_TEXT_BYTES or not UTF-8."""
        if n > MAX_TEXT_BYTES:
            self.seek(n)
            return None
        if self.f.tell() + n > self.end:
            raise _Stop
        try:
            return self.f.read(n).decode("utf-8")
        except UnicodeDecodeError:
            return None


def _entry(r: _Reader, end: int) -> tuple[str | None, str | None]:
    """(key, value) of the StringStringEntryProto ending at ``end`` (unknown fields skipped, the last of a
    repeated one kept, as protobuf reads it)."""
    fields: dict[int, str | None] = {1: "", 2: ""}
    while r.f.tell() < end:
        tag = r.tag()
        if tag & 7 == _LEN and tag >> 3 in (1, 2):
            fields[tag >> 3] = r.text(r.varint())
        else:
            r.skip(tag & 7, tag >> 3)
    if r.f.tell() != end:
        raise _Stop
    return fields[1], fields[2]


def read_metadata_props(path: str | Path) -> list[tuple[str | None, str | None]]:
    """The ``(key, value)`` entries of ``path``'s metadata_props, in file order; a key or value that is not
    UTF-8 or is over MAX_TEXT_BYTES is None. A file this walk cannot follow (not a protobuf, a length past
    its end) gives the entries read up to there: onnxruntime and OpenVINO parse the file themselves and
    refuse what is malformed."""
    entries: list[tuple[str | None, str | None]] = []
    with open(path, "rb") as f:
        r = _Reader(f, f.seek(0, 2))
        f.seek(0)
        try:
            while f.tell() < r.end:
                tag = r.tag()
                if tag & 7 == _LEN and tag >> 3 == METADATA_PROPS:
                    length = r.varint()
                    if f.tell() + length > r.end:
                        raise _Stop
                    entry_end = f.tell() + length
                    r.end, outer = entry_end, r.end
                    try:
                        entries.append(_entry(r, entry_end))
                    finally:
                        r.end = outer
                else:
                    r.skip(tag & 7, tag >> 3)
        except _Stop:
            pass
        except _TooMany:
            raise ModelMetadataError(f"{path} holds more than {MAX_FIELDS} top-level protobuf fields or metadata "
                                     "fields; an export has a few dozen: the file is crafted or was not written by "
                                     "`sofi-edge export`.") from None
    return entries
