"""steady_heap keeps a training step's freed blocks for the next step (far fewer page faults) and gives
the memory back on exit; under mmap_blocks a pass of other block sizes takes fresh mmaps instead of
growing the heap, inside it or after it, and only for its duration; training numerics do not depend
on it. The allocator measurements run in a
fresh interpreter, whose heap no other test has shaped."""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from ulap.training.heap import steady_heap

ROOT = Path(__file__).resolve().parents[3]
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")

PROBE = textwrap.dedent("""
    import json, resource, numpy as np, torch
    from pipeline.memory import rss_mb
    from ulap.training.heap import mmap_blocks, release_free, steady_heap
    torch.set_num_threads(1)

    def step_faults(steps=3):
        # activations of ~50 MB, above glibc's largest mmap threshold, as a ULAP training step has
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(256, 2048), torch.nn.GELU(), torch.nn.Linear(2048, 256))
        x = torch.randn(6000, 256)
        for _ in range(2):
            net(x).square().mean().backward()
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for _ in range(steps):
            net(x).square().mean().backward()
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

    out = {"outside": step_faults()}
    with steady_heap():
        out["inside"] = step_faults()
    junk = [np.ones(12_000) for _ in range(3_000)]   # ~290 MB of heap blocks, then one that pins the top
    pin = np.ones(12_000)
    del junk
    before_entry = rss_mb()
    with steady_heap():
        out["entry_released_mb"] = before_entry - rss_mb()
    del pin
    base = rss_mb()
    with steady_heap():
        big = np.ones((64 << 20) // 8)
        del big
        out["held_mb"] = rss_mb() - base
        release_free()
        out["released_mb"] = rss_mb() - base
    out["after_exit_mb"] = rss_mb() - base

    import ctypes

    class Mallinfo2(ctypes.Structure):
        _fields_ = [(f, ctypes.c_size_t) for f in
                    "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost".split()]

    libc = ctypes.CDLL(None)
    libc.mallinfo2.restype = Mallinfo2

    def beyond_free(extra_mb=100, mb=2):
        # blocks of `mb` MB worth the heap's free bytes and `extra_mb` more, then freed: how far the heap
        # grew (MB) and how many blocks were fresh mmaps
        before = libc.mallinfo2()
        blocks = [np.ones((mb << 20) // 8) for _ in range(int(before.fordblks / (mb << 20)) + extra_mb // mb)]
        after = libc.mallinfo2()
        del blocks
        return {"grew_mb": (after.arena - before.arena) / 2 ** 20, "mmaps": after.hblks - before.hblks}

    with steady_heap():
        out["steady"] = beyond_free()
        with mmap_blocks():
            out["passing"] = beyond_free()
        out["back_to_steady"] = beyond_free()
    big = np.ones((64 << 20) // 8)
    del big                # glibc raises a dynamic threshold to a freed mmap's size (up to 32 MiB)
    with mmap_blocks():    # outside steady_heap: the risk-bank pass after training
        out["after_exit_passing"] = beyond_free()
    out["after_exit"] = beyond_free()
    print(json.dumps(out))
""")


@pytest.fixture(scope="module")
def probe() -> dict:
    done = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_steps_fault_far_less_inside(probe):
    assert probe["outside"] > 10_000                 # the default heap re-faults the large blocks every step
    assert probe["inside"] < probe["outside"] / 5


def test_memory_is_held_inside_and_returned_on_exit(probe):
    assert probe["held_mb"] > 40                     # freed, kept for the next step
    assert probe["after_exit_mb"] < 20               # trimmed on exit


def test_entry_gives_back_what_was_freed_before(probe):
    assert probe["entry_released_mb"] > 200          # building the examples' freed blocks


def test_release_free_gives_the_held_pages_back_inside(probe):
    assert probe["released_mb"] < 20                 # between a training and a validation pass


def test_a_pass_under_mmap_blocks_does_not_grow_the_heap(probe):
    steady, passing, back = probe["steady"], probe["passing"], probe["back_to_steady"]
    assert steady["mmaps"] == 0 and steady["grew_mb"] >= 90        # steady: every block from the heap
    assert passing["grew_mb"] == 0 and passing["mmaps"] >= 45      # beyond the free blocks: fresh mmaps
    assert back["mmaps"] == 0 and back["grew_mb"] >= 90            # steady again after it


def test_mmap_blocks_after_exit_is_scoped(probe):
    passing, after = probe["after_exit_passing"], probe["after_exit"]
    assert passing["grew_mb"] == 0 and passing["mmaps"] >= 45      # 2 MiB blocks: fresh mmaps under it
    assert after["mmaps"] == 0 and after["grew_mb"] >= 90          # then from the heap again (32 MiB)


def test_training_is_bitwise_the_same_inside():
    def one_step():
        torch.manual_seed(0)
        layer = torch.nn.Linear(512, 512)
        opt = torch.optim.AdamW(layer.parameters(), lr=1e-3)
        layer(torch.randn(4096, 512)).square().mean().backward()
        opt.step()
        return layer.weight.detach().clone()

    plain = one_step()
    with steady_heap():
        steady = one_step()
    assert torch.equal(plain, steady)
