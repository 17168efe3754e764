"""ulap/deploy/allocator.py: a serving process's request threads share glibc's main arena, so the
local path run from a pool thread keeps its buffers between calls instead of faulting them in again.

Each case runs in a fresh interpreter: arena settings are process-wide and fixed once a thread has
its arena."""
import json
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

import ulap.cli.serve as serve
import ulap.deploy.proxy as proxy
from ulap.deploy import allocator

ROOT = Path(__file__).resolve().parents[3]
glibc = pytest.mark.skipif(allocator._libc() is None, reason="glibc only")

ARENAS = textwrap.dedent("""
    import ctypes, re, sys, threading
    from ulap.deploy.allocator import single_arena
    libc = ctypes.CDLL(None)
    libc.open_memstream.restype = ctypes.c_void_p
    libc.open_memstream.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_size_t)]
    libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
    libc.fclose.argtypes = [ctypes.c_void_p]

    def arenas():   # glibc's own report: one <heap nr="..."> per arena
        buf, size = ctypes.c_void_p(), ctypes.c_size_t()
        stream = libc.open_memstream(ctypes.byref(buf), ctypes.byref(size))
        libc.malloc_info(0, stream)
        libc.fclose(stream)
        return len(re.findall(r'<heap nr="[0-9]+">', ctypes.string_at(buf, size.value).decode()))

    applied = single_arena() if sys.argv[1] == "single" else None
    before = arenas()
    t = threading.Thread(target=lambda: [bytearray(1 << 16) for _ in range(8)])
    t.start(); t.join()
    print(applied, before, arenas())
""")


def run(code: str, *args: str) -> str:
    out = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1]


@glibc
def test_a_new_thread_gets_its_own_arena_unless_single_arena():
    assert run(ARENAS, "default") == "None 1 2"
    assert run(ARENAS, "single") == "True 1 1"


FAULTS = textwrap.dedent("""
    import json, resource, sys
    from concurrent.futures import ThreadPoolExecutor
    import numpy as np
    from ulap.deploy.allocator import single_arena
    if sys.argv[2] == "single":
        single_arena()
    from ulap.training.artifact import load_local_predictor
    local = load_local_predictor(sys.argv[1], 2, "onnx", 1)
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2)]
    state, history = np.zeros(8, np.float32), np.zeros((16, 7), np.float32)
    pool = ThreadPoolExecutor(2)
    call = lambda: pool.submit(local.predict, views, state, history, 0).result()
    for _ in range(20):
        call()
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        call()
    print(json.dumps((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start) / 20))
""")


@glibc
def test_the_local_path_from_a_pool_thread_faults_in_no_pages(train_dir):
    pytest.importorskip("onnxruntime")
    single = json.loads(run(FAULTS, train_dir, "single"))
    default = json.loads(run(FAULTS, train_dir, "default"))
    # measured here: 670-1,700 minor faults per call in the thread's own arena (shrunk or unmapped when free),
    # none in the main arena once warm
    assert single <= 20, (single, default)


def test_the_cli_serves_from_the_main_heap_only_when_it_owns_the_process(monkeypatch):
    calls = []
    monkeypatch.setattr(proxy, "single_arena", lambda: calls.append("proxy"))
    monkeypatch.setattr(serve, "single_arena", lambda: calls.append("serve"))
    assert proxy.cli_main(["--upstream", "http://x", "--port", "0"]) == 2
    assert serve.cli_main(["--policy", "no-such-policy", "--port", "0"]) == 2
    assert calls == ["proxy", "serve"]
    stop = threading.Event()
    stop.set()
    assert proxy.cli_main(["--upstream", "http://x", "--port", "0"], stop_event=stop) == 2
    assert serve.cli_main(["--policy", "no-such-policy", "--port", "0"], stop_event=stop) == 2
    assert calls == ["proxy", "serve"]
