"""Under `max_memory_mb` the local executor runs fewer workers instead of running out of memory: a
stage starts with as many workers as fit at its last run's worker peak, and going over the limit
lets the running items finish and runs the rest in one worker fewer. Results never change."""
import os
import time

import pytest

from pipeline import memory
from pipeline.cli import parse_size_mb
from pipeline.errors import PipelineError
from pipeline.executors import Executor


def slow_pid(item):
    time.sleep(0.3)
    return item, os.getpid()


def heavy(item):
    """Hold 250 MB of touched memory for a second, then let it go."""
    block = bytearray(b"\x01") * (250 << 20)
    time.sleep(1.0)
    return item, os.getpid(), len(block) >> 20


def _pids(results) -> set[int]:
    return {r[1] for r in results}


def test_a_stage_starts_with_as_many_workers_as_fit_beside_this_process_at_its_last_peak():
    room = memory.rss_mb() + 250
    ex = Executor("local", 2, max_memory_mb=room)
    try:
        ex.begin("stage-a", expected_worker_mb=200)        # one 200 MB worker fits, two do not
        assert ex.pool_size() == 1
        one = ex.map(slow_pid, list(range(4)))
        ex.begin("stage-b", expected_worker_mb=100)        # two fit
        assert ex.pool_size() == 2
        two = ex.map(slow_pid, list(range(4)))
        ex.begin("stage-c")                                # never ran: all the workers
        assert ex.pool_size() == 2
    finally:
        ex.close()
    assert [r[0] for r in one] == [r[0] for r in two] == list(range(4))
    assert len(_pids(one)) == 1 and len(_pids(two)) == 2 and os.getpid() not in _pids(one) | _pids(two)


def test_going_over_the_limit_finishes_the_running_items_then_runs_one_worker_fewer(capsys):
    # two workers holding 250 MB each go over; one (and its ~20-100 MB of interpreter) stays under
    limit = memory.rss_mb() + 400
    ex = Executor("local", 2, max_memory_mb=limit)
    try:
        ex.begin("stage")
        out = ex.map(heavy, list(range(6)))
        assert ex.lowered == 1 and ex.pool_size() == 1
        ex.begin("next")                                   # a new stage starts from all the workers again
        assert ex.pool_size() == 2
    finally:
        ex.close()
    assert [r[0] for r in out] == list(range(6)) and all(r[2] == 250 for r in out)
    after = out[-2:]                                       # the last items ran after the drop, in one worker
    assert len(_pids(after)) == 1
    assert "over the" in capsys.readouterr().err


def test_never_fewer_than_one_worker_however_small_the_limit():
    ex = Executor("local", 2, max_memory_mb=1)
    try:
        ex.begin("stage", expected_worker_mb=500)
        out = ex.map(slow_pid, list(range(3)))
    finally:
        ex.close()
    assert [r[0] for r in out] == [0, 1, 2] and len(_pids(out)) == 1 and ex.lowered == 0


def test_without_a_limit_the_pool_is_all_the_workers():
    ex = Executor("local", 2)
    ex.begin("stage", expected_worker_mb=10_000)
    assert ex.pool_size() == 2


@pytest.mark.parametrize("text, mb", [("6G", 6144), ("6gb", 6144), ("3500M", 3500), ("1.5GiB", 1536),
                                      (" 800 MB ", 800)])
def test_sizes_parse_in_binary_units(text, mb):
    assert parse_size_mb(text) == mb


@pytest.mark.parametrize("text", ["", "6", "6T", "-1G", "0G", "lots"])
def test_a_size_that_does_not_parse_names_the_flag(text):
    with pytest.raises(PipelineError, match="--max-memory: expected a size"):
        parse_size_mb(text)


def test_the_limit_is_refused_on_ray_and_below_zero():
    with pytest.raises(PipelineError, match="--max-memory: bounds the local executor"):
        Executor("ray", 2, max_memory_mb=4096)
    with pytest.raises(PipelineError, match="--max-memory: expected a size above 0"):
        Executor("local", 2, max_memory_mb=0)


def test_a_run_under_a_limit_sizes_each_stage_by_its_last_worker_peak(demo):
    demo.cli("run", "numbers", "--workers", "2")
    assert demo.meta("numbers")["peak_rss_mb"]["workers"]          # the peak the next run sizes by
    before = (demo.artifact_dir("numbers") / "numbers.csv").read_text()
    proc = demo.cli("run", "numbers", "--force", "numbers", "--workers", "2", "--max-memory", "1M")
    assert len(demo.meta("numbers")["peak_rss_mb"]["workers"]) == 1   # one worker from the start ...
    assert "over the" not in proc.stderr                               # ... not lowered while running
    assert (demo.artifact_dir("numbers") / "numbers.csv").read_text() == before


def test_a_bad_limit_on_the_command_line_is_a_one_line_error(demo):
    proc = demo.cli("run", "--max-memory", "lots", check=False)
    err = proc.stderr.strip()
    assert proc.returncode != 0 and "--max-memory: expected a size such as 6G or 3500M, got 'lots'" in err
    assert len(err.splitlines()) == 1 and not (demo.root / "artifacts" / "numbers").exists()
