"""A steady allocator heap for training loops (glibc; a no-op elsewhere).

A training step allocates and frees the same large activation and dropout-mask tensors every step.
glibc serves blocks above its mmap threshold (at most 32 MiB) with fresh mmaps, so each step
faults in and zeroes those pages again: measured here on the default ULAP member (batch 96, one
thread), ~150,000 minor page faults and 0.4 s of system time per 2.0 s step. Inside `steady_heap()`
every block comes from the heap and freed memory stays there for the next step (1.5 s per step,
no faults after warmup; the numerics are untouched). On entry the heap is trimmed, so the pages that
building the examples freed are not carried under the training's blocks; on exit it is trimmed again
and large blocks go back to mmap, so the memory is returned once training ends.

Passes of other block sizes (validation at batch 256 inside the loop, the App. D risk-bank pass after
it) run under `mmap_blocks()`: blocks of 1 MiB and more are fresh mmaps for the duration, returned when
freed. Measured on the MT10 member's risk-bank pass: peak 1,031 -> 826 MB, and 742 -> 494 MB resident
once it ends, for ~10 % more time in that pass. The 1 MiB threshold is scoped, so the rest of the
process keeps the 32 MiB one.
"""
from __future__ import annotations

import ctypes
from contextlib import contextmanager

# mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_MMAP_MAX = -1, -3, -4
AFTER_MMAP_THRESHOLD = 32 << 20     # glibc's dynamic threshold's ceiling: blocks above it mmap again
PASS_MMAP_THRESHOLD = 1 << 20       # under mmap_blocks(): blocks of 1 MiB and more are fresh mmaps
AFTER_TRIM_THRESHOLD = 64 << 20
DEFAULT_MMAP_MAX = 65536
_steady = False                     # inside steady_heap() (glibc has no getter for its parameters)


def _libc():
    try:
        libc = ctypes.CDLL(None)
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def release_free() -> None:
    """Give the heap's free pages back to the system now (glibc `malloc_trim`, which also releases free
    pages inside the heap). Between a training pass and a validation pass, whose blocks differ in size,
    freed pages would otherwise stay resident and the two passes' leftovers add up over the epochs; the
    next step faults its pages in once again."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


@contextmanager
def mmap_blocks():
    """Serve blocks of 1 MiB and more by fresh mmaps for the duration, so a pass whose blocks differ in
    size from a training step's neither splits the steady heap's free blocks nor grows the heap, and its
    blocks go back to the system when freed. Afterwards: inside `steady_heap()` every block comes from
    the heap again; outside it the threshold is the 32 MiB that `steady_heap()` leaves on exit."""
    libc = _libc()
    if libc is None:
        yield
        return
    libc.mallopt(M_MMAP_MAX, DEFAULT_MMAP_MAX)
    libc.mallopt(M_MMAP_THRESHOLD, PASS_MMAP_THRESHOLD)
    try:
        yield
    finally:
        libc.mallopt(M_MMAP_THRESHOLD, AFTER_MMAP_THRESHOLD)
        if _steady:
            libc.mallopt(M_MMAP_MAX, 0)


@contextmanager
def steady_heap():
    """Keep freed blocks in the heap for the duration (see the module docstring)."""
    libc = _libc()
    if libc is None:
        yield
        return
    global _steady
    libc.malloc_trim(0)   # what came before (loading the examples: ~120-175 MB freed) does not stay resident
    libc.mallopt(M_MMAP_MAX, 0)
    libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
    _steady = True
    try:
        yield
    finally:
        _steady = False
        libc.mallopt(M_MMAP_MAX, DEFAULT_MMAP_MAX)
        libc.mallopt(M_MMAP_THRESHOLD, AFTER_MMAP_THRESHOLD)
        libc.mallopt(M_TRIM_THRESHOLD, AFTER_TRIM_THRESHOLD)
        libc.malloc_trim(0)
