"""Result files written into a folder the user names: replaced whole, never written through.

The folders ``eval --out``, ``synth --out`` and ``bench --out`` may hold what an earlier run, or
someone else, left at a result's name: a symlink (written through, a file outside the folder is
overwritten), a FIFO (opening it blocks the run) or a half-written file from a killed run. Each
result is therefore written under a fresh temporary name beside it and renamed over the name.
"""
from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np


def replace_file(path: Path, data: bytes) -> None:
    """``data`` as the file ``path``: written under a fresh temporary name beside it, then renamed over it
    (a symlink or FIFO there is replaced, not followed or opened); a folder there is an error naming it.
    The file gets the mode ``open()`` gives (mkstemp's is the owner's only)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name[:64]}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(fh.fileno(), 0o666 & ~umask)
            fh.write(data)
        if path.is_dir() and not path.is_symlink():
            raise IsADirectoryError(errno.EISDIR, "a folder is in the way of the file", str(path))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def encoded_image(path: Path, image: np.ndarray) -> bytes:
    """``image`` encoded by OpenCV in the format of ``path``'s suffix (OSError when it cannot be)."""
    ok, data = cv2.imencode(Path(path).suffix or ".png", image)
    if not ok:
        raise OSError(f"OpenCV cannot encode {path}")
    return data.tobytes()


def unwritable_folder(folder: Path, flag: str = "--out") -> str | None:
    """Why result files cannot be written into ``folder`` (made if missing), or None; asked before the work,
    so that hours of it are not lost at the end."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"{flag} {folder}: cannot make the folder ({exc.strerror or exc})"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{flag} {folder}: the folder is not writable"
    return None
