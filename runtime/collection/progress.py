"""Progress of a collection run on stderr: rows done, rows/s, failures; and the final summary."""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Summary:
    """What a run did. ``computed``: rows that came back from the workers in this run."""

    out: Path
    total: int                  # inputs in this run's list (or Dataset rows seen)
    skipped: int                # already in the output folder before this run
    computed: int = 0
    failed: int = 0             # failed rows written by this run
    failed_total: int = 0       # failed rows in the whole table
    duplicates: int = 0         # rows Ray delivered twice (retries), dropped
    attempts: int = 0           # Ray executions (1 unless a worker failure stopped one)
    seconds: float = 0.0
    parts: list[Path] = field(default_factory=list)
    pending: list[str] = field(default_factory=list)   # inputs left without a row (workers kept failing)
    complete: bool = False      # the last execution went through every pending input

    @property
    def rows_per_s(self) -> float:
        return self.computed / self.seconds if self.seconds > 0 else 0.0

    def line(self) -> str:
        text = (f"{self.computed} row(s) calibrated in {self.seconds:.1f} s ({self.rows_per_s:.2f} rows/s), "
                f"{self.failed} failed, {self.skipped} already done (skipped), {len(self.parts)} part file(s) "
                f"written to {self.out}")
        if self.pending:
            text += f"; {len(self.pending)} input(s) left without a row"
        elif not self.complete:             # a Dataset's inputs are not listed: say that some may be missing
            text += "; the run stopped before every input had a row (rerun the same command to finish it)"
        if self.attempts > 1:
            text += f", {self.attempts - 1} restart(s) after worker failures"
        return text

    def table(self):
        """The whole output folder as a ``pyarrow.Table`` (see ``results.read_table``)."""
        from runtime.collection.results import read_table
        return read_table(self.out)


class Progress:
    """Redraws one line on a terminal (at most ``interval`` s apart), else prints a line every ``log_every`` s."""

    def __init__(self, total: int | None, enabled: bool = True, interval: float = 0.5, log_every: float = 10.0) -> None:
        self.total, self.enabled = total, enabled
        self.tty = enabled and sys.stderr.isatty()
        self.interval = interval if self.tty else log_every
        self.start = self._last = time.monotonic()

    def update(self, done: int, failed: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < self.interval:
            return
        self._last = now
        rate = done / (now - self.start) if now > self.start else 0.0
        left = None if self.total is None else self.total - done
        eta = f", ETA {left / rate:.0f} s" if rate > 0 and left else ""
        of = "" if self.total is None else f"/{self.total}"
        text = f"{done}{of} rows, {rate:.2f} rows/s, {failed} failed{eta}"
        if self.tty:
            sys.stderr.write("\r\033[K" + text)
        else:
            sys.stderr.write(text + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()
