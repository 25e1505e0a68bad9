"""The heap in use, to show that a code path run many times leaves nothing behind (tests of leaks)."""
from __future__ import annotations

import ctypes
import gc
from typing import Callable

HEAP_MEASURED = hasattr(ctypes.CDLL(None), "mallinfo2")     # glibc 2.33 or newer


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                     "fsmblks", "uordblks", "fordblks", "keepcost")]


def heap_in_use() -> int:
    """Bytes in use on the heap: allocated chunks of every arena plus mmap'd ones."""
    libc = ctypes.CDLL(None)
    libc.mallinfo2.restype = _MallInfo2
    info = libc.mallinfo2()
    return int(info.uordblks + info.hblkhd)


def heap_growth(call: Callable[[], None], calls: int, windows: int = 5, warmup: int = 300,
                samples: int = 50) -> int:
    """How much a leak would have grown the heap in use per ``calls`` calls: the least rise, between
    consecutive windows of ``calls`` calls, of the window's floor (its lowest of ``samples`` readings), after
    ``warmup`` calls fill caches and pools. A leak raises every floor by its bytes × ``calls``. The
    allocator's churn (per-thread caches of freed chunks count as in use, and an exception's objects are
    freed in bursts) lifts single readings, not the floor; a one-off step (a pool grown once under load)
    lifts one rise, not the least."""
    for _ in range(warmup):
        call()
    every = max(calls // samples, 1)
    floors = []
    for _ in range(windows + 1):
        gc.collect()
        floor = heap_in_use()
        for i in range(calls):
            call()
            if (i + 1) % every == 0:
                floor = min(floor, heap_in_use())
        floors.append(floor)
    return min(b - a for a, b in zip(floors, floors[1:]))


def refused(run: Callable[[], object], match: str) -> Callable[[], None]:
    """``run`` as a call that must raise an error whose message contains ``match``."""
    def call() -> None:
        try:
            run()
        except Exception as exc:               # the engine's own error type; its message is checked
            assert match in str(exc), str(exc)
            return
        raise AssertionError(f"expected a refusal containing {match!r}")
    return call
