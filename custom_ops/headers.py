"""Locate onnxruntime's C/C++ headers for building custom-op libraries.

The PyPI onnxruntime wheel ships no headers. They come from, in order:

1. ``$ONNXRUNTIME_INCLUDE_DIR`` (e.g. the ``include/`` folder of an official
   onnxruntime release archive);
2. a cache folder (:func:`custom_ops.paths.headers_dir`) filled earlier;
3. Debian 13 (trixie)'s ``libonnxruntime-dev``, downloaded with ``apt-get
   download`` through a temporary sources list and unpacked with ``dpkg -x``.
   The system's APT configuration and package lists are left untouched and
   nothing is installed.

Headers older than the runtime are fine: the C API is append-only and the
library asks for the headers' own ``ORT_API_VERSION``.
"""
from __future__ import annotations

import getpass
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

from custom_ops.paths import headers_dir
from custom_ops.errors import CustomOpBuildError

INCLUDE_ENV: str = "ONNXRUNTIME_INCLUDE_DIR"
DEBIAN_SUITE: str = "trixie"
DEBIAN_PACKAGE: str = "libonnxruntime-dev"
DEFAULT_ARCHIVE: str = "http://deb.debian.org/debian"
DEFAULT_KEYRING: Path = Path("/usr/share/keyrings/debian-archive-keyring.gpg")
REQUIRED_HEADERS: tuple[str, ...] = (
    "onnxruntime_c_api.h", "onnxruntime_cxx_api.h", "onnxruntime_cxx_inline.h",
    "onnxruntime_lite_custom_op.h", "onnxruntime_float16.h")
_FIX = (f"set {INCLUDE_ENV} to the include/ folder of an official onnxruntime release "
        f"archive (onnxruntime-linux-x64-<version>.tgz)")


def _header_folder(root: Path) -> Path | None:
    """``root`` or ``root/onnxruntime`` if it holds every required header."""
    for candidate in (root, root / "onnxruntime"):
        if all((candidate / h).is_file() for h in REQUIRED_HEADERS):
            return candidate
    return None


def ort_include_dir(*, fetch: bool = True) -> Path:
    """Folder holding ``onnxruntime_c_api.h`` and the lite custom-op header.

    Raises ``CustomOpBuildError`` when none is configured, cached or (with
    ``fetch``) downloadable.
    """
    configured = os.environ.get(INCLUDE_ENV, "").strip()
    if configured:
        folder = _header_folder(Path(configured).expanduser())
        if folder is None:
            raise CustomOpBuildError(
                f"{INCLUDE_ENV}={configured} lacks some of {', '.join(REQUIRED_HEADERS)}; "
                f"point it at the folder that holds onnxruntime_c_api.h")
        return folder
    cached = _header_folder(headers_dir())
    if cached is not None:
        return cached
    if not fetch:
        raise CustomOpBuildError(f"onnxruntime headers are not cached in {headers_dir()}; {_FIX}")
    return fetch_debian_headers(headers_dir())


def _deb822_entries(text: str) -> list[dict[str, str]]:
    """Paragraphs of a deb822 ``.sources`` file as lower-cased key -> value."""
    entries = []
    for block in re.split(r"\n\s*\n", text):
        fields: dict[str, str] = {}
        key = None
        for line in block.splitlines():
            if line.startswith("#") or not line.strip():
                continue
            if line[0] in " \t" and key:  # continuation line
                fields[key] += " " + line.strip()
            elif ":" in line:
                key, _, val = line.partition(":")
                key = key.strip().lower()
                fields[key] = val.strip()
        if fields:
            entries.append(fields)
    return entries


def _one_line_entries(text: str) -> list[dict[str, str]]:
    """``deb [opts] uri suite components`` lines in deb822 field form."""
    entries = []
    for line in text.splitlines():
        match = re.match(r"^\s*(deb)\s+(?:\[([^\]]*)\]\s+)?(\S+)\s+(\S+)\s*(.*)$", line)
        if not match:
            continue
        fields = {"types": match[1], "uris": match[3], "suites": match[4], "components": match[5]}
        for opt in (match[2] or "").split():
            k, _, v = opt.partition("=")
            fields[k.lower()] = v
        entries.append(fields)
    return entries


def debian_archive(apt_dir: Path = Path("/etc/apt")) -> tuple[str, Path]:
    """The Debian archive URL and ``signed-by`` keyring the system's APT sources use.

    Picks the first ``deb`` entry of the main archive (not the security
    archive); falls back to deb.debian.org with Debian's archive keyring.
    """
    entries: list[dict[str, str]] = []
    one_line = [apt_dir / "sources.list", *sorted((apt_dir / "sources.list.d").glob("*.list"))]
    for path in one_line:
        if path.is_file():
            entries += _one_line_entries(path.read_text(errors="replace"))
    for path in sorted((apt_dir / "sources.list.d").glob("*.sources")):
        entries += _deb822_entries(path.read_text(errors="replace"))
    for fields in entries:
        if "deb" not in fields.get("types", "").split() or fields.get("enabled", "yes").lower() == "no":
            continue
        for uri in fields.get("uris", "").split():
            if uri.rstrip("/").endswith("/debian"):
                keyring = fields.get("signed-by", "").strip()
                return uri.rstrip("/"), Path(keyring) if keyring.startswith("/") else DEFAULT_KEYRING
    return DEFAULT_ARCHIVE, DEFAULT_KEYRING


def _run(cmd: list[str], cwd: Path) -> None:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip()[-2000:]
        raise CustomOpBuildError(
            f"fetching the onnxruntime headers failed: `{' '.join(cmd)}` exited with "
            f"{proc.returncode}:\n{tail}\nCheck access to Debian's archive, or {_FIX}")


def fetch_debian_headers(dest: Path) -> Path:
    """Download Debian trixie's ``libonnxruntime-dev`` and unpack its headers into ``dest``.

    Returns the folder holding ``onnxruntime_c_api.h`` (``dest/onnxruntime``).
    """
    for tool in ("apt-get", "dpkg"):
        if shutil.which(tool) is None:
            raise CustomOpBuildError(f"cannot fetch the onnxruntime headers: `{tool}` is not available; {_FIX}")
    uri, keyring = debian_archive()
    if not keyring.is_file():
        raise CustomOpBuildError(f"cannot fetch the onnxruntime headers: keyring {keyring} is missing; {_FIX}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="ort-headers-", dir=dest.parent) as tmp_name:
        tmp = Path(tmp_name)
        sources = tmp / "sources.list"
        sources.write_text(f"deb [signed-by={keyring}] {uri} {DEBIAN_SUITE} main\n")
        for sub in ("lists/partial", "cache/archives/partial", "deb", "unpacked"):
            (tmp / sub).mkdir(parents=True)
        # Every path apt would write to points into tmp, so the system's own
        # sources, lists and caches stay as they are.
        opts = ["-q", "-o", f"Dir::Etc::SourceList={sources}", "-o", "Dir::Etc::SourceParts=/dev/null",
                "-o", f"Dir::State::Lists={tmp / 'lists'}", "-o", f"Dir::Cache={tmp / 'cache'}",
                "-o", "Dir::Cache::pkgcache=", "-o", "Dir::Cache::srcpkgcache=",
                "-o", "Dir::Etc::Preferences=/dev/null", "-o", "Dir::Etc::PreferencesParts=/dev/null",
                "-o", f"APT::Sandbox::User={getpass.getuser()}"]
        _run(["apt-get", *opts, "update"], tmp)
        _run(["apt-get", *opts, "download", DEBIAN_PACKAGE], tmp / "deb")
        debs = sorted((tmp / "deb").glob(f"{DEBIAN_PACKAGE}_*.deb"))
        if not debs:
            raise CustomOpBuildError(f"apt-get download left no {DEBIAN_PACKAGE} .deb; {_FIX}")
        _run(["dpkg", "-x", str(debs[-1]), str(tmp / "unpacked")], tmp)
        unpacked = tmp / "unpacked" / "usr" / "include"
        if _header_folder(unpacked) is None:
            raise CustomOpBuildError(f"{debs[-1].name} lacks the onnxruntime headers; {_FIX}")
        staged = tmp / "staged"
        shutil.copytree(unpacked, staged)
        if dest.exists() and _header_folder(dest) is None:
            shutil.rmtree(dest)  # an incomplete cache from an interrupted run
        try:
            os.replace(staged, dest)  # atomic: a half-copied cache is never seen
        except OSError:
            if _header_folder(dest) is None:  # not merely another process finishing first
                raise
    folder = _header_folder(dest)
    assert folder is not None
    return folder
