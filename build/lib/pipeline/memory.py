"""Resident memory of this process: its peak since the last reset, and giving freed memory back.

Linux keeps a process's peak resident set (VmHWM) and resets it on `echo 5 > /proc/self/clear_refs`,
which is how a long-lived worker reports its peak per stage. Elsewhere the peak is the lifetime
`ru_maxrss` and a reset does nothing.
"""
from __future__ import annotations

import ctypes
import gc
import resource
import sys

_MB = 1 << 20


def _status_kb(field: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def peak_rss_mb() -> float:
    """Peak resident memory of this process since the last `reset_peak()` (MB)."""
    kb = _status_kb("VmHWM")
    if kb is None:   # macOS reports bytes, Linux kilobytes
        raw = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return raw / _MB if sys.platform == "darwin" else raw / 1024
    return kb / 1024


def rss_mb() -> float:
    """Current resident memory of this process (MB); 0 where /proc is absent."""
    kb = _status_kb("VmRSS")
    return (kb or 0) / 1024


def reset_peak() -> None:
    """Start a new peak window at the current resident size (Linux; a no-op elsewhere)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def trim() -> None:
    """Return the allocator's free pages to the system (glibc malloc_trim; a no-op elsewhere)."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def give_back() -> None:
    """Collect garbage, then `trim()`."""
    gc.collect()
    trim()
