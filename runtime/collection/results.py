"""The output folder of a collection run: part files written atomically, read back as one table.

``results.parquet/`` (or ``results.jsonl/``) holds ``part-<run>-<seq>.parquet`` (or
``.jsonl``) files — a folder that pyarrow, pandas, DuckDB, Spark and
``ray.data.read_parquet`` read as one table — plus ``_sofi_edge_run.json``, what
produced the rows (calibrator, model digest, options), checked when a run resumes.

Atomicity: a part is written under a hidden temporary name, fsync'ed, then renamed
into place (``os.replace`` is atomic on POSIX), so a crash leaves either a whole part
or a stray temporary file, which the next run deletes; a part that exists is complete.
Resume: the keys (``input``) of every part are the inputs already done; duplicates
cannot enter through ``PartWriter`` and ``read_table`` drops any left by hand-copied
parts (first occurrence wins). One run at a time per folder (an advisory lock,
released by the OS even when the run is killed).
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable

from runtime.collection.rows import KEY, record_to_row, row_to_record, rows_to_table
from runtime.errors import CollectionError

FORMATS = {".parquet": "parquet", ".jsonl": "jsonl"}
META_NAME = "_sofi_edge_run.json"
LOCK_NAME = ".sofi_edge.lock"
TMP_PREFIX = ".tmp-"
MAX_META_BYTES = 1 << 16          # what produced the rows: a few hundred bytes
MAX_RECORD_BYTES = 1 << 24        # a JSON Lines row: ~0.5 kB, ~100 kB with --include-lines
MAX_PART_BYTES = 1 << 29          # a part: 256 rows by default (0.1-25 MB)


def output_format(out: str | Path) -> str:
    """"parquet" or "jsonl" from the output folder's suffix."""
    fmt = FORMATS.get(Path(out).suffix.lower())
    if fmt is None:
        raise CollectionError(f"output {out}: name it *.parquet or *.jsonl (a folder of part files in that format).")
    return fmt


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:                       # e.g. Windows: directories cannot be opened; rename is durable enough
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ResultsFolder:
    """The part files of one output folder; ``open()`` locks it, checks what it holds, cleans up."""

    def __init__(self, out: str | Path) -> None:
        self.path = Path(out)
        self.format = output_format(out)
        self.ext = "." + self.format
        self._meta = self.path / META_NAME
        self._lock = None

    # ---------------------------------------------------------------- opening
    def open(self, identity: dict[str, Any],
             comparable: Callable[[dict[str, Any]], dict[str, Any]] = lambda d: d, relative: bool | None = False,
             upgrade: Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]] | None = None) -> str:
        """Create/lock the folder, refuse results of another calibrator, remove crash leftovers; return the
        folder that the rows' relative keys are relative to.

        The record held and ``identity`` are compared as ``comparable`` makes them (what decides the rows),
        after ``upgrade(record, identity)`` where given (``identity`` as an older record would have held it).
        ``relative``: this run's keys include paths relative to the working directory (True), cannot
        (False), or may (None: a Dataset's, known only as they arrive; see ``note_relative``). A row is
        found again by its key: a relative one from another working directory names another file.
        """
        if self.path.exists() and not self.path.is_dir():
            raise CollectionError(f"output {self.path} exists and is not a folder; choose another --out.")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:          # a file where a parent folder should be, a read-only file system
            raise CollectionError(f"cannot create the output folder {self.path} ({exc.strerror or exc}); choose "
                                  "another --out.") from None
        self._take_lock()
        try:
            base = self._check_record(identity, comparable, relative, upgrade)
        except BaseException:
            self.close()                # a refused run leaves the folder free (its caller may hold the error)
            raise
        for stale in self.path.glob(TMP_PREFIX + "*"):
            if stale.is_file() or stale.is_symlink():
                stale.unlink(missing_ok=True)     # a part whose writer died before the rename
        return base

    def _check_record(self, identity: dict[str, Any], comparable: Callable[[dict[str, Any]], dict[str, Any]],
                      relative: bool | None,
                      upgrade: Callable[[dict[str, Any], dict[str, Any]], dict[str, Any]] | None) -> str:
        """``open``'s comparison of the folder's record with this run's (the lock held)."""
        cwd = os.getcwd()
        here = {"cwd": cwd} if relative else {}
        meta = self._meta
        if meta.exists() or meta.is_symlink():
            record = self._read_meta(meta)
            if not self.part_files():       # no row yet (its first run stopped on a broken model): start afresh
                self._write_meta(meta, {**identity, **here})
                return cwd
            given = upgrade(record, identity) if upgrade is not None else identity
            held, want = dict(comparable(record)), dict(comparable(given))
            held_cwd = held.pop("cwd", None)
            want.pop("cwd", None)
            if held != want:
                diff = sorted(k for k in set(held) | set(want) if held.get(k) != want.get(k))
                raise CollectionError(
                    f"{self.path} holds results of another run configuration (differs in {', '.join(diff)}); "
                    "resume with the same model and options, or write to another --out.")
            if relative is not False and held_cwd is not None and held_cwd != cwd:
                raise CollectionError(
                    f"{self.path} holds results of inputs given relative to {held_cwd}, and this run's are relative "
                    f"to {cwd} (paths given so, or a Dataset's): the same names would be other files. Run from "
                    f"{held_cwd}, give absolute paths, or write to another --out.")
            # Kept up to date: an older record takes this run's fields; the first run with relative inputs (the
            # folder held absolute ones, or was written before the working directory was recorded) says where.
            updated = dict(identity if given is not identity else record)
            if held_cwd is not None or relative:
                updated["cwd"] = held_cwd if held_cwd is not None else cwd
            if updated != record:
                self._write_meta(meta, updated)
            return held_cwd or cwd
        if self.part_files():
            raise CollectionError(f"{self.path} has part files but no {META_NAME}; it was not written by "
                                  "sofi-edge: choose another --out.")
        self._write_meta(meta, {**identity, **here})
        return cwd

    def note_relative(self, cwd: str) -> None:
        """Record ``cwd`` as where the rows' relative keys are relative to, unless the record already says
        (a Dataset's first relative key)."""
        record = self._read_meta(self._meta)
        if "cwd" not in record:
            self._write_meta(self._meta, {**record, "cwd": cwd})

    def _write_meta(self, meta: Path, identity: dict[str, Any]) -> None:
        try:
            self._atomic_write(meta, json.dumps(identity, indent=1, sort_keys=True).encode())
        except OSError as exc:
            raise CollectionError(f"cannot write {meta} ({exc.strerror or exc}); choose another --out.") from None

    @staticmethod
    def _open_regular(path: Path, flags: int) -> int:
        """A descriptor of ``path`` if it is a regular file, not followed through a link. Opened without
        blocking and checked after opening: a FIFO in its place would hang the run, a link to /dev/zero
        fill the memory."""
        try:
            fd = os.open(path, flags | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0), 0o644)
        except OSError as exc:
            if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                what = "writable" if flags & (os.O_WRONLY | os.O_RDWR) else "readable"
                raise CollectionError(f"{path} cannot be opened ({exc.strerror}): it is not {what} here; fix its "
                                      "permissions or choose another --out.") from None
            raise CollectionError(f"{path} cannot be opened ({exc.strerror or exc}); it is not the file sofi-edge "
                                  "writes there: remove it.") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise CollectionError(f"{path} is not a regular file; it is not the file sofi-edge writes there: "
                                  "remove it.")
        return fd

    def _read_meta(self, meta: Path) -> dict[str, Any]:
        """The folder's record of what produced its rows: at most MAX_META_BYTES holding a JSON object."""
        with os.fdopen(self._open_regular(meta, os.O_RDONLY), "rb") as f:
            data = f.read(MAX_META_BYTES + 1)
        try:
            if len(data) > MAX_META_BYTES:
                raise ValueError(f"more than {MAX_META_BYTES} bytes")
            held = json.loads(data.decode("utf-8"))
        except (ValueError, RecursionError) as exc:      # RecursionError: 60 000 nested brackets
            raise CollectionError(f"{meta} is unreadable ({exc}); delete the folder to start over.") from None
        if not isinstance(held, dict):
            raise CollectionError(f"{meta} holds a JSON {type(held).__name__}, not the record sofi-edge writes; "
                                  "delete the folder to start over.")
        return held

    def _take_lock(self) -> None:
        try:
            import fcntl
        except ImportError:                       # no advisory locks (Windows): one run per folder is on the user
            return
        handle = os.fdopen(self._open_regular(self.path / LOCK_NAME, os.O_WRONLY | os.O_CREAT | os.O_APPEND), "a")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            raise CollectionError(f"another run is writing to {self.path}; wait for it or choose another --out.") from None
        self._lock = handle

    def close(self) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    # ---------------------------------------------------------------- reading
    def part_files(self) -> list[Path]:
        """Complete parts, in write order (names sort by run start time, then sequence)."""
        return sorted(p for p in self.path.glob("part-*" + self.ext) if p.is_file())

    def read_part(self, part: Path, columns: list[str] | None = None) -> list[dict[str, Any]]:
        """A part's rows (``columns``: only those, for Parquet)."""
        try:
            if self.format == "parquet":
                import pyarrow.parquet as pq
                meta = pq.ParquetFile(part).metadata
                held = sum(meta.row_group(i).total_byte_size for i in range(meta.num_row_groups))
                if held > MAX_PART_BYTES:            # a 27 KB zstd part of 1M rows took 592 MB to scan
                    raise ValueError(f"it holds {held} bytes uncompressed, more than a part's {MAX_PART_BYTES}")
                return pq.read_table(part, columns=columns).to_pylist()
            if part.stat().st_size > MAX_PART_BYTES:
                raise ValueError(f"it is over {MAX_PART_BYTES} bytes, more than a part's")
            rows = []
            with open(part, encoding="utf-8") as f:
                # A line at most MAX_RECORD_BYTES: a 400 MB part of one line took 815 MB to scan.
                while line := f.readline(MAX_RECORD_BYTES + 1):
                    if len(line) > MAX_RECORD_BYTES:
                        raise ValueError(f"a line longer than {MAX_RECORD_BYTES} characters")
                    if line.strip():
                        rows.append(record_to_row(json.loads(line)))
            return rows
        except Exception as exc:      # pyarrow/json raise many types; all mean the same: this file is bad
            raise CollectionError(f"part file {part} is unreadable ({exc}); delete it and rerun to recompute "
                                  "its inputs.") from exc

    def scan(self) -> tuple[set[str], set[str]]:
        """(inputs already in the folder, those of them that failed)."""
        keys: set[str] = set()
        failed: set[str] = set()
        for part in self.part_files():
            for r in self.read_part(part, columns=[KEY, "ok"]):
                if not isinstance(r.get(KEY), str) or not isinstance(r.get("ok"), bool):
                    raise CollectionError(f"part file {part} holds a row whose {KEY!r} is no string or whose 'ok' "
                                          "is no boolean; delete it and rerun to recompute its inputs.")
                keys.add(r[KEY])
                if not r["ok"]:
                    failed.add(r[KEY])
        return keys, failed

    # ---------------------------------------------------------------- writing
    def _atomic_write(self, final: Path, data: bytes | None = None, writer=None) -> None:
        tmp = final.with_name(TMP_PREFIX + final.name)
        # Whatever sits at the temporary name goes first: a FIFO planted there hung the write, a link was
        # written through (and then renamed into place).
        if tmp.is_symlink() or tmp.exists():
            try:
                tmp.unlink()
            except OSError as exc:
                raise CollectionError(f"{tmp} is in the way and cannot be removed ({exc.strerror or exc}); remove "
                                      "it.") from None
        if writer is not None:
            writer(tmp)
        else:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o644)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, final)
        _fsync_dir(final.parent)

    def write_part(self, rows: list[dict[str, Any]], name: str) -> Path:
        """Write ``rows`` as part ``name`` (without suffix), atomically."""
        final = self.path / (name + self.ext)
        try:
            if self.format == "parquet":
                import pyarrow.parquet as pq
                table = rows_to_table(rows)
                self._atomic_write(final, writer=lambda tmp: pq.write_table(table, tmp))
            else:
                text = "".join(json.dumps(row_to_record(r), allow_nan=False) + "\n" for r in rows)
                self._atomic_write(final, text.encode("utf-8"))
        except OSError as exc:          # a full disk, the folder gone or made read-only
            with contextlib.suppress(OSError):
                final.with_name(TMP_PREFIX + final.name).unlink(missing_ok=True)
            raise CollectionError(f"cannot write a part of {len(rows)} row(s) to {self.path} ({exc.strerror or exc}); "
                                  "the parts written before are kept: make room (or fix the folder) and rerun the "
                                  "same command to resume.") from None
        return final


def canonical_key(key: str, base: str | None) -> str:
    """An input's key as rows are compared: a relative path joined to ``base`` (the folder the run's and the
    output folder's relative keys are relative to), so that ``photos/x.jpg`` and ``/base/photos/x.jpg`` are
    one input, written once."""
    return key if base is None or os.path.isabs(key) else os.path.join(base, key)


class PartWriter:
    """Buffers rows and writes them as parts of ``part_rows`` rows, or every ``part_seconds``.

    Rows whose key is already written (or buffered) are dropped and counted in
    ``duplicates``: what makes each input appear exactly once whatever Ray retried.
    """

    def __init__(self, folder: ResultsFolder, written: set[str], part_rows: int = 256,
                 part_seconds: float = 30.0, base: str | None = None) -> None:
        self.folder, self.base = folder, base
        self.keys = {self.canonical(k) for k in written}
        self.part_rows, self.part_seconds = max(1, int(part_rows)), float(part_seconds)
        self.run = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:8]
        self.buffer: list[dict[str, Any]] = []
        self.parts: list[Path] = []
        self.rows = self.failed = self.duplicates = 0
        self.broken = False
        self._last = time.monotonic()

    def canonical(self, key: str) -> str:
        """``key`` as the writer compares it (``canonical_key`` with this run's ``base``)."""
        return canonical_key(key, self.base)

    def has(self, key: str) -> bool:
        """Whether ``key``'s input has a row (in the folder, or written or buffered by this run)."""
        return self.canonical(key) in self.keys

    def add(self, rows: Iterable[dict[str, Any]]) -> int:
        """Buffer the new rows among ``rows`` (flushing when due); returns how many were new."""
        new = 0
        for row in rows:
            key = self.canonical(row[KEY])
            if key in self.keys:
                self.duplicates += 1
                continue
            self.keys.add(key)
            self.buffer.append(row)
            self.failed += not row["ok"]
            new += 1
        self.rows += new
        if len(self.buffer) >= self.part_rows or (self.buffer and time.monotonic() - self._last >= self.part_seconds):
            self.flush()
        return new

    def flush(self) -> None:
        """Write the buffered rows as one part (nothing when empty). After a part could not be written,
        nothing more is tried: the run is ending with that error, and trying again would raise it again."""
        if self.buffer and not self.broken:
            try:
                self.parts.append(self.folder.write_part(self.buffer, f"part-{self.run}-{len(self.parts):06d}"))
            except CollectionError:
                self.broken = True
                raise
            self.buffer = []
        self._last = time.monotonic()


def read_table(out: str | Path):
    """The output folder as one ``pyarrow.Table``: one row per input, ordered by input index, then key."""
    folder = ResultsFolder(out)
    if not folder.path.is_dir():
        raise CollectionError(f"no results folder at {out}.")
    rows, seen = [], set()
    for part in folder.part_files():
        for row in folder.read_part(part):
            if row[KEY] not in seen:
                seen.add(row[KEY])
                rows.append(row)
    return rows_to_table(rows).sort_by([("index", "ascending"), (KEY, "ascending")])
