"""The heap of a serving process: every thread served from glibc's main arena.

A policy server (`ulap serve`, `ulap proxy`) runs each request in a pool thread, and glibc gives each
such thread an arena of its own. A thread's arena lives in heaps of at most 64 MiB that glibc shrinks
or unmaps as soon as their top is free, so the local path's per-call buffers (ONNX Runtime without its
CPU arena, the views as float32) were faulted in afresh at every call from a pool thread. Measured on
one 2-member predictor, two processes side by side: 670-1,700 minor page faults and 1.4-3.4 ms of
system time per call from a pool thread's own arena, none (0.01 ms) from the main arena, which keeps
them between calls. The threads take turns at the GIL and run one request each, so sharing one arena
costs them little.
"""
from __future__ import annotations

import ctypes

M_ARENA_MAX = -8   # mallopt parameter (malloc.h)


def _libc():
    try:
        libc = ctypes.CDLL(None)
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "gnu_get_libc_version") else None


def single_arena() -> bool:
    """Serve threads created from now on from the main arena (mallopt M_ARENA_MAX = 1). Call it before
    the process starts the threads that allocate; a thread that already has an arena keeps it. Returns
    whether it took effect (False where the C library is not glibc)."""
    libc = _libc()
    return bool(libc is not None and libc.mallopt(M_ARENA_MAX, 1) == 1)
