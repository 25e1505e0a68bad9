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


def heap_growth(call: Callable[[], None], calls: int, windows: int = 5, warmup: int = 300) -> int:
    """The least growth of the heap in use over ``windows`` runs of ``calls`` calls each, after ``warmup``
    calls (caches and pools filled). A leak grows the heap in every window; the allocator's own churn
    (per-thread caches of freed chunks, which count as in use) moves it up or down by a bounded amount, so
    the least of a few windows shows a leak and not the churn."""
    for _ in range(warmup):
        call()
    growth = []
    for _ in range(windows):
        gc.collect()
        before = heap_in_use()
        for _ in range(calls):
            call()
        gc.collect()
        growth.append(heap_in_use() - before)
    return min(growth)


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
