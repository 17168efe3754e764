"""Per-process resources of the workers (simulators, encoders, predictors, servers), built once and bounded.

Workers are long-lived processes that run many items; building a simulator or exporting an ONNX
graph per item would dominate. Every cache of the jobs goes through `cached`, which keeps at most
`LIMITS[kind]` resources of a kind (least recently used goes first) and closes what it drops.
`release()` drops everything: the executor calls it in a worker when the items of a new stage reach
it, so a worker holds one stage's resources at a time; `clear()` does the same for tests.

Building a resource frees much of what it allocated (a robosuite scene's XML and compiler scratch,
largely in glibc's per-thread arenas: ~100-300 MB per scene, measured), and those pages stay resident
under what the item allocates next. `cached` gives them back (`release_free`) as soon as the build
returns, so they do not add to the worker's peak; the executor's trim after the item comes too late.
"""
from __future__ import annotations

import ctypes
from collections import OrderedDict
from typing import Any, Callable, Hashable

# At most this many of a kind per process. A simulator with its render context holds 250-450 MB
# (robosuite, measured), so a worker keeps one: stages hand out a task's items one after another
# (Context.map's `group`). An evaluate item needs at most two predictors (single and ensemble
# alternate) and two frame encoders (a learned base's and RT-Cache's / ACT's).
LIMITS = {"env": 1, "local_predictor": 2, "frame_encoder": 2, "learned_base": 1, "risk_model": 1,
          "act_policy": 1, "rt_cache_memory": 1, "policy_server": 2}
DEFAULT_LIMIT = 2

_CACHE: "OrderedDict[tuple[str, Hashable], Any]" = OrderedDict()


def release_free() -> None:
    """Give the allocator's free pages back to the system now (glibc `malloc_trim`, every arena; a no-op
    elsewhere). Kept here rather than imported from ulap.training.heap, so that the stages which only
    simulate or encode do not key on the training code."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _close(resource: Any) -> None:
    close = getattr(resource, "close", None) or getattr(resource, "stop", None)
    if callable(close):
        try:
            close()
        except Exception:   # a resource that fails to close is dropped all the same
            pass


def cached(kind: str, key: Hashable, build: Callable[[], Any]) -> Any:
    """The resource of `kind` for `key` in this process, built by `build()` on first use."""
    full = (kind, key)
    if full in _CACHE:
        _CACHE.move_to_end(full)
        return _CACHE[full]
    same = [k for k in _CACHE if k[0] == kind]
    for old in same[: max(0, len(same) - LIMITS.get(kind, DEFAULT_LIMIT) + 1)]:
        _close(_CACHE.pop(old))
    _CACHE[full] = resource = build()
    release_free()   # the build's freed scratch (module docstring)
    return resource


def held() -> list[tuple[str, Hashable]]:
    """The (kind, key) pairs this process holds, least recently used first."""
    return list(_CACHE)


def clear(kind: str | None = None) -> None:
    for full in [k for k in _CACHE if kind is None or k[0] == kind]:
        _close(_CACHE.pop(full))


def release() -> None:
    """Drop every resource (a new stage's items reached this process)."""
    clear()
