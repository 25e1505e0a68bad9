"""Where an exporter's output may go: checked before any work, written under a temporary name beside it
and renamed into place, so a failed or killed run never leaves a partial file at the output's name."""
from __future__ import annotations

import os
import secrets
from pathlib import Path

from runtime.errors import SofiEdgeError


def check_output_path(out: Path, sources: tuple, error: type[SofiEdgeError]) -> None:
    """Refuse, before any work, an output that cannot be a file written beside its name: no file name
    ('.', '/'), a folder, one of ``sources`` itself (writing would destroy it), a missing or read-only
    folder, a name the system refuses (too long). The folder is the name's own, not a symlink's target:
    the file is renamed into it, and a link at ``out`` is replaced, never written through."""
    try:
        _check(out, sources, error)
    except OSError as exc:
        raise error(f"cannot write {out}: {exc.strerror or exc}.") from None


def _check(out: Path, sources: tuple, error: type[SofiEdgeError]) -> None:
    if out.name in ("", ".", ".."):
        raise error(f"cannot write the output to {out}: give a file name, not a folder.")
    if out.is_dir():
        raise error(f"cannot write the output to {out}: it is a folder; give a file name.")
    for src in sources:
        if src is not None and out.exists() and Path(src).exists() and os.path.samefile(out, src):
            raise error(f"cannot write the output to {out}: it is the input {src}, which it would destroy; "
                        "give another name.")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise error(f"cannot write {out}: folder {parent} does not exist.")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise error(f"cannot write {out}: permission denied.")


def temporary_path(out: Path) -> Path:
    """A fresh hidden name beside ``out`` to write to and rename from, starting with ``out``'s own name (at
    most 64 bytes of it, so that the name stays legal: a 245-character name is, and with a prefix and
    suffix added it was not) so that a file a killed run left behind says whose it was."""
    head = os.fsdecode(os.fsencode(out.name)[:64])     # 64 bytes (a character may take 4), not characters
    return out.with_name(f".{head}.sofi-edge-{secrets.token_hex(8)}.tmp")
