"""What a collection run works on: files and folders → keyed work items, or error rows for bad paths.

Folders are expanded as ``sofi-edge calibrate`` expands them (recursively, image types
only, sorted), so ``index`` — the position in that list — orders the table like the
single-process output. The key of an input is its path as listed; a path listed twice
is calibrated once. Videos are not expanded into frames here: a frame-accurate seek
is codec-dependent and decoding a whole video on the driver would make it the
bottleneck, so a video gets an error row that says what to do instead.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

from runtime.pipeline.sources import expand_inputs, is_utf8, printable
from runtime.collection.rows import error_row

NOT_UTF8_MARK = "(name not UTF-8)"
NOT_UTF8 = ("its name is not valid UTF-8, which the results' input column (Parquet strings, JSON) cannot hold; "
            "rename the file, or calibrate it without --ray")
VIDEO_UNSUPPORTED = ("videos are not calibrated with --ray (frames would be decoded one after another on one "
                     "worker); run `sofi-edge calibrate VIDEO` without --ray, or extract frames first (e.g. "
                     "`ffmpeg -i clip.mp4 -vf fps=2 frames/%06d.png`) and pass the folder")


@dataclass(frozen=True)
class WorkItem:
    """One image to calibrate: its position in the input list, its key and its path."""

    index: int
    key: str
    path: str


def list_work(paths: Iterable[str]) -> tuple[list[WorkItem], list[dict[str, Any]]]:
    """Work items of the images among ``paths``, and error rows for missing paths, empty folders and videos."""
    sources, bad = expand_inputs([str(p) for p in paths])
    items: list[WorkItem] = []
    failed: list[dict[str, Any]] = []
    seen: set[str] = set()
    index = 0
    for raw, why in bad:
        key = raw if is_utf8(raw) else _odd_key(raw)
        if key not in seen:
            seen.add(key)
            failed.append(error_row(key, index, f"{printable(raw)}: {why}", "ImageReadError"))
            index += 1
    for source in sources:
        name = str(source.path)
        key = name if is_utf8(name) else _odd_key(name)
        if key in seen:
            continue
        seen.add(key)
        if key != name:
            failed.append(error_row(key, index, f"{printable(name)}: {NOT_UTF8}", "ImageReadError"))
        elif source.video:
            failed.append(error_row(key, index, f"{key}: {VIDEO_UNSUPPORTED}", "ImageReadError"))
        else:
            items.append(WorkItem(index, key, key))
        index += 1
    return items, failed


def input_key(name: str) -> str:
    """An input's name as a key and in JSON: itself when it is UTF-8, else ``_odd_key``."""
    return name if is_utf8(name) else _odd_key(name)


def _odd_key(name: str) -> str:
    """The key of a name that is not UTF-8: its bytes as ``\\xNN`` and its backslashes doubled (so that two
    names never share one), marked so that a real name which reads the same is another key."""
    return f"{printable(name.replace(chr(92), chr(92) * 2))} {NOT_UTF8_MARK}"
