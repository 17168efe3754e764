"""Local worker processes stay warm across map calls (per-process resources are built once per run);
results keep item order; a failing item closes the pool and the next call starts a fresh one."""
import os

import pytest

from pipeline.executors import Executor


def pid_of(item):
    return item, os.getpid()


def boom(item):
    if item == 2:
        raise ValueError("item 2 failed")
    return item


def test_workers_stay_warm_across_map_calls():
    ex = Executor("local", 2)
    try:
        first = ex.map(pid_of, list(range(6)))
        second = ex.map(pid_of, list(range(6, 12)))
    finally:
        ex.close()
    assert [i for i, _ in first + second] == list(range(12))
    assert {p for _, p in second} <= {p for _, p in first} and os.getpid() not in {p for _, p in first}


def test_a_failure_closes_the_pool_and_the_next_map_works():
    ex = Executor("local", 2)
    try:
        with pytest.raises(ValueError, match="item 2 failed"):
            ex.map(boom, list(range(5)))
        assert ex.map(boom, [0, 1, 3]) == [0, 1, 3]
    finally:
        ex.close()


_HELD: list = []   # a worker's "resources": released by `release_held` when a new scope's items arrive


def hold(item):
    _HELD.append(bytearray(item << 20))   # item MB, kept until released
    return len(_HELD)


def release_held():
    _HELD.clear()


@pytest.mark.parametrize("workers", [1, 2])
def test_a_new_scope_releases_what_the_last_one_held_and_peaks_are_per_scope(workers):
    ex = Executor("local", workers, release=f"{__name__}:release_held")
    try:
        ex.begin("stage-a")
        held_a = ex.map(hold, [64] * 4)
        peaks_a = ex.peaks_mb()
        again = ex.map(hold, [1, 1])           # same scope: what it built stays
        ex.begin("stage-b")
        held_b = ex.map(hold, [1] * 4)
        peaks_b = ex.peaks_mb()
    finally:
        ex.close()
    assert max(held_a) >= 2 and min(again) > 1           # held across map calls of one scope
    assert min(held_b) == 1 and max(held_b) <= 4         # a new scope: each process starts from nothing
    assert set(peaks_a) and all(mb >= 64 for mb in peaks_a.values())
    # 256 MB held in scope a; scope b's peak window starts after the release
    assert sum(peaks_b.values()) < sum(peaks_a.values()) - 100


def test_without_a_scope_nothing_is_released():
    ex = Executor("local", 1, release=f"{__name__}:release_held")
    try:
        first = ex.map(hold, [1, 1])
        second = ex.map(hold, [1])
    finally:
        ex.close()
        release_held()
    assert second[0] == first[-1] + 1


def test_workers_grown_past_the_bound_are_replaced_at_the_next_scope():
    ex = Executor("local", 2, release=f"{__name__}:release_held", recycle_mb=400)
    try:
        ex.begin("small")
        ex.map(pid_of, list(range(4)))
        small = set(ex.worker_rss_mb())
        ex.begin("still-small")                       # workers far below the bound: kept
        assert ex.recycled == 0 and small <= set(ex.worker_rss_mb())
        ex.map(hold_forever, [600] * 2)               # each worker that ran one now holds 600 MB
        assert max(ex.worker_rss_mb().values()) > 400
        before = set(ex.worker_rss_mb())
        ex.begin("next")
        fresh = {p for _, p in ex.map(pid_of, list(range(4)))}
    finally:
        ex.close()
    assert ex.recycled == 1 and small and fresh and not fresh & before


def test_a_lone_item_runs_in_a_fresh_worker_not_beside_idle_ones_above_the_bound():
    ex = Executor("local", 2, release=f"{__name__}:release_held", recycle_mb=400)
    try:
        ex.begin("stage")
        small = {p for _, p in ex.map(pid_of, list(range(4)))}
        (lone,) = ex.map(pid_of, [0])                  # small workers: kept, and one of them runs it
        assert ex.recycled == 0 and lone[1] in small and lone[1] != os.getpid()
        ex.map(hold_forever, [600] * 2)
        busy = set(ex.worker_rss_mb())
        (lone,) = ex.map(pid_of, [0])                  # the fat pool is let go first
        assert ex.recycled == 1 and lone[1] not in busy | {os.getpid()}
        assert set(ex.worker_rss_mb()) == {lone[1]}    # one fresh worker for one item
    finally:
        ex.close()


def test_one_worker_runs_every_item_in_the_calling_process():
    ex = Executor("local", 1)
    try:
        assert {p for _, p in ex.map(pid_of, [0, 1])} == {os.getpid()} and ex._pool is None
    finally:
        ex.close()


_FOREVER: list = []


def hold_forever(item):
    block = bytearray(item << 20)
    block[::4096] = b"x" * len(block[::4096])   # touch every page so it is resident
    _FOREVER.append(block)
    return item


def slow_first(item):
    """Item 0 finishes last: the items after it are done before it."""
    import time

    time.sleep(1.5 if item == 0 else 0.01)
    return item, os.getpid()


def test_imap_unordered_hands_results_out_as_they_finish_and_never_waits_on_a_slow_one():
    ex = Executor("local", 2)
    try:
        pairs = list(ex.imap_unordered(slow_first, list(range(12))))
    finally:
        ex.close()
    assert sorted(i for i, _ in pairs) == list(range(12)) and all(i == r[0] for i, r in pairs)
    # item 0 took 1.5 s on one worker while the other ran the rest: it comes last, nothing waited on it
    assert pairs[-1][0] == 0


def test_imap_unordered_with_one_worker_runs_in_item_order_here():
    ex = Executor("local", 1)
    try:
        assert list(ex.imap_unordered(pid_of, [5, 6])) == [(0, (5, os.getpid())), (1, (6, os.getpid()))]
        assert list(ex.imap_unordered(pid_of, [])) == [] and ex.map(pid_of, []) == []
    finally:
        ex.close()


def test_a_failing_item_in_imap_unordered_closes_the_pool_and_raises():
    ex = Executor("local", 2)
    try:
        got = []
        with pytest.raises(ValueError, match="item 2 failed"):
            for pair in ex.imap_unordered(boom, list(range(5))):
                got.append(pair)
        assert 2 not in {i for i, _ in got} and ex._pool is None
        assert ex.map(boom, [0, 1, 3]) == [0, 1, 3]
    finally:
        ex.close()


def hold_where(item):
    return os.getpid(), hold(item)


def _counts(results) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for pid, n in results:
        out.setdefault(pid, []).append(n)
    return {pid: sorted(ns) for pid, ns in out.items()}


@pytest.mark.parametrize("workers", [1, 2])
def test_a_fresh_map_starts_from_nothing_within_its_scope(workers):
    """Per process, a map's items count on from what the scope's earlier maps held, a fresh map's from 0."""
    ex = Executor("local", workers, release=f"{__name__}:release_held")
    try:
        ex.begin("stage")
        first = _counts(ex.map(hold_where, [8] * 4))
        kept = _counts(ex.map(hold_where, [1] * 4))
        fresh = _counts(ex.map(hold_where, [1] * 4, fresh=True))
        after = _counts(ex.map(hold_where, [1] * 4))       # the fresh map's scope goes on
    finally:
        ex.close()
        release_held()

    def continues(later, earlier):
        return all(ns == list(range(len(earlier.get(pid, [])) + 1, len(earlier.get(pid, [])) + len(ns) + 1))
                   for pid, ns in later.items())

    assert continues(kept, first) and continues(after, fresh)
    assert continues(fresh, {}) and sum(map(len, first.values())) == 4
    if workers == 1:   # in process: the same process let go of what it held
        assert set(fresh) == set(first) == {os.getpid()}
    else:              # fresh worker processes
        assert not set(fresh) & (set(first) | set(kept))


def test_a_fresh_map_runs_in_fresh_workers():
    ex = Executor("local", 2, release=f"{__name__}:release_held")
    try:
        ex.begin("stage")
        warm = {p for _, p in ex.map(pid_of, list(range(4)))}
        fresh = {p for _, p in ex.map(pid_of, list(range(4)), fresh=True)}
        after = {p for _, p in ex.map(pid_of, list(range(4)))}   # the fresh workers stay warm after it
    finally:
        ex.close()
    assert ex.recycled == 1 and warm and fresh and not fresh & warm and after <= fresh


def test_a_retiring_map_closes_its_workers_after_the_last_result():
    ex = Executor("local", 2, release=f"{__name__}:release_held")
    try:
        ex.begin("stage")
        warm = {p for _, p in ex.map(pid_of, list(range(4)))}
        retired = {p for _, p in ex.map(pid_of, list(range(4)), retire=True)}
        assert ex._pool is None and ex.recycled == 1
        after = {p for _, p in ex.map(pid_of, list(range(4)))}   # the next map starts new workers
    finally:
        ex.close()
    assert retired <= warm and after and not after & warm
