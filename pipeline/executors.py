"""One map API for fan-out work: in-process, local worker processes, or a Ray cluster.

Results come back in item order and must depend only on the item (seeds derive from item
identity), so the executor and worker count never change an artifact.

Local worker processes are started on the first map call and kept until `close()`, so the
per-process resources a worker builds (simulators, ONNX graphs, loaded predictors) serve every
later map call of the same stage instead of being rebuilt per call. Each map runs in a *scope*
(`begin(scope)`, the engine's stage instance and key): the first item of a new scope in a process
calls the application's `release` hook (its caches let go of the previous stage's resources), hands
freed memory back to the system and starts a new peak-memory window, so a worker holds one stage's
resources at a time and reports its peak resident memory per stage (`peaks_mb()`). What a process
cannot give back (imported libraries, allocator fragmentation) stays with it, so at a new scope, and
before a map of one item, local workers resident above `recycle_mb` are let go (the next map starts
fresh ones). A `fresh` map is a scope of its own within the stage's, run by fresh workers (its items
need nothing that ran before them, and their peak should not sit on another's leftovers). With more than one worker every item runs in a worker, a lone one too, so
the calling process, which lives for the whole run, does not grow with the items' work;
`imap_unordered` hands (index, result) pairs out as items finish, so a caller that writes and drops
each holds the few it has not read yet, not all. Ray (a local one or an existing
cluster, with its code, version and store checks and retries) lives in `pipeline.ray_cluster`.

`max_memory_mb` bounds the resident memory of the calling process and its local workers together by
running fewer workers, never by failing: a stage starts with as many workers as the limit leaves room
for at the peak its workers reached when it last ran (`begin(scope, expected_worker_mb)`), and when
the processes together go over the limit while items run, no new item is started until the running
ones finish, and the rest run in one worker fewer. The limit cannot go below one worker: a single
item larger than the limit still runs.
"""
from __future__ import annotations

import importlib
import os

from pipeline import memory
from pipeline.errors import PipelineError
from pipeline.progress import Progress

EXECUTORS = ("local", "ray")
RAY_RETRIES = 3       # an item lost with its Ray worker or node is re-run this often
RECYCLE_MB = 700.0    # a local worker above this at a stage boundary is replaced (a fresh one starts in 2-3 s)
MEMORY_POLL_S = 0.5   # how often a map under `max_memory_mb` samples the processes' resident memory


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def die_with_parent(parent: int) -> None:
    """Worker initializer: the worker is killed when the process that started it dies, however it dies
    (SIGKILL, OOM, a closed terminal), so no warm worker outlives its run holding its memory. Linux:
    prctl(PR_SET_PDEATHSIG, SIGKILL); elsewhere, and for a parent already gone, a watchdog thread
    polls the parent's pid."""
    import signal
    import threading
    import time

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)   # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


_SCOPE: list = [None]   # the scope this process last ran an item in


def enter_scope(scope, release: str) -> None:
    """In the process about to run an item of `scope`: on a change of scope, release the previous one's
    resources (`release`: "module:function", imported only then), give the memory back and start a new
    peak window."""
    if scope is None or _SCOPE[0] == scope:
        return
    if _SCOPE[0] is not None and release:
        module, _, function = release.partition(":")
        getattr(importlib.import_module(module), function)()
    memory.give_back()
    memory.reset_peak()
    _SCOPE[0] = scope


class Scoped:
    """`fn(item)` run inside a scope; returns (result, pid, peak resident MB of the scope so far)."""

    def __init__(self, fn, scope, release: str):
        self.fn, self.scope, self.release = fn, scope, release

    def __call__(self, item):
        enter_scope(self.scope, self.release)
        out = self.fn(item)
        memory.trim()   # an item's buffers (frames, encoded episodes) go back before the next one
        return out, os.getpid(), round(memory.peak_rss_mb(), 1)


class Executor:
    def __init__(self, kind: str = "local", workers: int | None = None, ray_address: str | None = None,
                 release: str = "", recycle_mb: float = RECYCLE_MB, ray_ship_code: bool = True,
                 ray_retries: int | None = None, ray_store: str = "auto", max_memory_mb: float | None = None):
        if kind not in EXECUTORS:
            raise PipelineError(f"--executor: unknown executor '{kind}'; expected one of {', '.join(EXECUTORS)}")
        if workers is not None and workers < 1:
            raise PipelineError(f"--workers: expected an integer >= 1, got {workers}")
        if max_memory_mb is not None:
            if not max_memory_mb > 0:
                raise PipelineError(f"--max-memory: expected a size above 0, got {max_memory_mb} MB")
            if kind == "ray":
                raise PipelineError("--max-memory: bounds the local executor's workers; on Ray, give the nodes "
                                    "their memory (ray start --memory) instead")
        self.max_memory_mb = max_memory_mb
        self._cap: int | None = None     # workers allowed for the rest of the scope after going over the limit
        self._expected_mb: float | None = None
        self.lowered = 0           # times a map went over max_memory_mb and dropped a worker (tests, logs)
        self.kind = kind
        self.workers = workers or default_workers()
        self.ray_address = ray_address
        self.ray_ship_code = ray_ship_code
        self.ray_retries = RAY_RETRIES if ray_retries is None else ray_retries
        if ray_store not in ("auto", "shared", "transfer"):
            raise PipelineError(f"--ray-store: expected auto, shared or transfer, got {ray_store!r}")
        self.ray_store = ray_store
        self.deployment = None     # pipeline.ray_cluster.Deployment: what cluster nodes must share (the engine sets it)
        self._ray = None
        self._pool = None
        self._pool_size = 0
        self.release = release     # the application's "module:function" that drops a scope's resources
        self._scope = self._scope_base = None
        self._maps = 0             # fresh maps within the scope (each a scope of its own)
        self._peaks: dict[int, float] = {}
        self.recycle_mb = recycle_mb
        self.recycled = 0          # worker pools replaced at a stage boundary (tests, logs)

    def begin(self, scope, expected_worker_mb: float | None = None) -> None:
        """Start a scope (one stage instance): later map items run in it; peaks are counted afresh.
        `expected_worker_mb`: the largest worker peak of the scope's last run, if known (sizes the pool
        under `max_memory_mb`)."""
        self._scope = self._scope_base = scope
        self._maps = 0
        self._peaks = {}
        self._cap, self._expected_mb = None, expected_worker_mb
        self._shed_idle_workers()          # the next map starts fresh workers
        enter_scope(scope, self.release)   # in-process items and the stage body share this process

    def worker_rss_mb(self) -> dict[int, float]:
        """{pid: resident MB} of the live local worker processes (empty without a pool or /proc)."""
        procs = getattr(self._pool, "_processes", None) or {}
        out = {}
        for pid in list(procs):
            try:
                with open(f"/proc/{pid}/status") as fh:
                    kb = next((int(l.split()[1]) for l in fh if l.startswith("VmRSS:")), None)
            except (OSError, ValueError):
                continue
            if kb is not None:
                out[pid] = kb / 1024
        return out

    def tree_rss_mb(self) -> float:
        """Resident MB of this process and its live local workers together."""
        return memory.rss_mb() + sum(self.worker_rss_mb().values())

    def pool_size(self) -> int:
        """Workers the next local map runs with: all of them, or under `max_memory_mb` as many as fit
        beside this process at the scope's expected worker peak, and never more than the scope was
        lowered to; at least one."""
        n = self.workers
        if self.max_memory_mb is None:
            return n
        if self._expected_mb:
            n = min(n, int((self.max_memory_mb - memory.rss_mb()) // self._expected_mb))
        if self._cap is not None:
            n = min(n, self._cap)
        return max(1, n)

    def peaks_mb(self) -> dict[int, float]:
        """{pid: peak resident MB} of every process that ran an item of the current scope."""
        return dict(self._peaks)

    def _record(self, wrapped):
        out, pid, peak = wrapped
        self._peaks[pid] = max(self._peaks.get(pid, 0.0), peak)
        return out

    def map(self, fn, items: list, desc: str = "items", fresh: bool = False, retire: bool = False) -> list:
        """`fn` over `items`, results in item order. `fresh`: these items need none of what ran before them
        (a stage's demonstrations, then their features; training after encoding) and run in fresh workers
        (in process, with --workers 1, after the process released its resources)."""
        out: list = [None] * len(items)
        for i, result in self.imap_unordered(fn, items, desc, fresh=fresh, retire=retire):
            out[i] = result
        return out

    def imap_unordered(self, fn, items: list, desc: str = "items", fresh: bool = False, retire: bool = False):
        """(item index, result) pairs as the items finish, every item submitted at once (no worker waits on
        a slow one): a caller that writes each result and drops it holds the finished ones it has not
        read yet, never all of them (on Ray: all of them, then one at a time). `retire`: the local worker
        pool that ran the items is closed after the last result (Ray's workers are Ray's to manage)."""
        items = list(items)
        progress = Progress(desc, len(items))
        if not items:
            return iter(())
        call = Scoped(fn, self._fresh_scope() if fresh else self._scope, self.release)
        if self.kind == "ray":
            if self._ray is None:
                from pipeline.ray_cluster import RayCluster

                self._ray = RayCluster(self.ray_address, self.workers, self.deployment, self.ray_retries)
            return enumerate(self._ray.map(call, items, desc, progress, self._record))
        if self.workers == 1:
            return self._imap_here(call, items, progress)
        if len(items) == 1 and not fresh:
            # a lone item (a behaviour cloning, a latency measurement) runs in a worker, not here: what
            # it leaves behind (allocator pages, libraries) goes when that worker is recycled, while the
            # calling process lives for the whole run
            self._shed_idle_workers()
        results = (self._imap_processes(call, items, progress) if self.max_memory_mb is None
                   else self._imap_bounded(call, items, progress))
        return self._retiring(results) if retire else results

    def _retiring(self, results):
        yield from results
        self._close_pool()
        self.recycled += 1

    def _fresh_scope(self):
        """A new scope within the current one, run by fresh worker processes: nothing an earlier map or
        stage left in a worker (its resources, libraries, allocator pages) sits beside these items."""
        self._maps += 1
        self._scope = f"{self._scope_base}#{self._maps}"
        if self._pool is not None:
            self._close_pool()
            self.recycled += 1
        return self._scope

    def _imap_here(self, call, items, progress):
        for i, item in enumerate(items):
            yield i, self._record(call(item))
            progress.update()

    def _shed_idle_workers(self) -> None:
        """Before a lone item, close a warm pool whose workers hold more than `recycle_mb`: one of them
        would run it beside the other idling on its stage's resources (a learned base's behaviour cloning
        beside a 1.4 GB simulator worker), and the next scope would replace them anyway."""
        if self._pool is not None and max(self.worker_rss_mb().values(), default=0.0) > self.recycle_mb:
            self._close_pool()
            self.recycled += 1

    def _processes(self, size: int | None = None):
        """The warm pool of worker processes (started on first use; restarted to change its size)."""
        size = size or self.workers
        if self._pool is not None and self._pool_size != size:
            self._close_pool()
        if self._pool is None:
            # imported here: a fully cached run never needs them
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("spawn")  # fork is unsafe with GL contexts and torch thread pools
            self._pool_size = size
            self._pool = ProcessPoolExecutor(max_workers=size, mp_context=ctx,
                                             initializer=die_with_parent, initargs=(os.getpid(),))
        return self._pool

    def _imap_processes(self, fn, items, progress):
        from concurrent.futures import FIRST_COMPLETED, wait

        pool = self._processes()
        pending = {pool.submit(fn, item): i for i, item in enumerate(items)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                yield from self._hand_out(done, pending, progress)
        except BaseException:    # an item failed, or the caller stopped reading (its own error)
            for fut in pending:
                fut.cancel()
            self._close_pool()   # a failed or broken pool is never reused
            raise

    def _hand_out(self, done, pending: dict, progress):
        """(index, result) of the finished futures `done`, several at once in item order, each taken
        out of `pending` (future -> item index)."""
        for fut in sorted(done, key=pending.get):
            i = pending.pop(fut)
            result = self._record(fut.result())
            progress.update()
            yield i, result

    def _imap_bounded(self, fn, items, progress):
        """`_imap_processes` under `max_memory_mb`: at most `pool_size()` items run at once; going over
        the limit stops new submissions, lets the running items finish (their results are handed out
        as they come) and restarts the pool with one worker fewer, which the rest of the scope keeps."""
        import sys
        from collections import deque
        from concurrent.futures import FIRST_COMPLETED, wait

        size = self.pool_size()
        pool = self._processes(size)
        queue, pending = deque(enumerate(items)), {}
        try:
            while queue or pending:
                while queue and len(pending) < size:
                    i, item = queue.popleft()
                    pending[pool.submit(fn, item)] = i
                done, _ = wait(pending, timeout=MEMORY_POLL_S, return_when=FIRST_COMPLETED)
                yield from self._hand_out(done, pending, progress)
                if size > 1 and queue and (used := self.tree_rss_mb()) > self.max_memory_mb:
                    size = self._cap = size - 1
                    self.lowered += 1
                    print(f"[memory] {used / 1024:.2f} GB in use, over the {self.max_memory_mb / 1024:.2f} GB "
                          f"limit: the running items finish, then {size} worker(s)", file=sys.stderr, flush=True)
                    yield from self._hand_out(wait(pending).done, pending, progress)
                    pool = self._processes(size)
        except BaseException:    # as in _imap_processes: a failed or broken pool is never reused
            for fut in pending:
                fut.cancel()
            self._close_pool()
            raise

    def _close_pool(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def close(self) -> None:
        self._close_pool()
        if self._ray is not None:
            self._ray.close()
            self._ray = None
