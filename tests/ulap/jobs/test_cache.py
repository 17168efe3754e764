"""Worker caches are bounded per kind (least recently used goes first, and is closed) and `release`
drops everything."""
import pytest

from ulap.jobs import cache


class Resource:
    def __init__(self, name):
        self.name, self.closed = name, False

    def close(self):
        self.closed = True


@pytest.fixture(autouse=True)
def empty_cache():
    cache.clear()
    yield
    cache.clear()


def test_each_kind_keeps_at_most_its_limit_and_closes_the_least_recently_used(monkeypatch):
    monkeypatch.setitem(cache.LIMITS, "thing", 2)
    a = cache.cached("thing", "a", lambda: Resource("a"))
    b = cache.cached("thing", "b", lambda: Resource("b"))
    assert cache.cached("thing", "a", lambda: Resource("a2")) is a      # a is now the most recent
    c = cache.cached("thing", "c", lambda: Resource("c"))
    assert b.closed and not a.closed and not c.closed
    assert cache.held() == [("thing", "a"), ("thing", "c")]
    other = cache.cached("other", "a", lambda: Resource("x"))           # kinds are bounded separately
    assert not a.closed and len(cache.held()) == 3 and other.name == "x"


def test_release_closes_and_drops_everything():
    items = [cache.cached(kind, 0, lambda k=kind: Resource(k)) for kind in ("env", "local_predictor")]
    cache.release()
    assert cache.held() == [] and all(r.closed for r in items)
    rebuilt = cache.cached("env", 0, lambda: Resource("again"))
    assert rebuilt.name == "again"


def test_a_build_gives_its_freed_scratch_back_at_once_and_a_hit_does_not_trim(monkeypatch):
    calls = []
    monkeypatch.setattr(cache, "release_free", lambda: calls.append(len(cache.held())))
    cache.cached("env", "a", lambda: Resource("a"))
    assert calls == [1]                       # after the build, with the resource in the cache
    cache.cached("env", "a", lambda: Resource("again"))
    assert calls == [1]
    cache.cached("local_predictor", "b", lambda: Resource("b"))
    assert calls == [1, 2]


def test_release_free_returns_freed_heap_pages():
    """The trim itself, on glibc: pages freed inside the heap (a block kept above them) go back."""
    import ctypes

    libc = ctypes.CDLL(None)
    if not hasattr(libc, "malloc_trim"):
        pytest.skip("not glibc")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]

    def rss_mb():
        with open("/proc/self/status") as fh:
            return next(int(l.split()[1]) for l in fh if l.startswith("VmRSS")) / 1024

    blocks = [libc.malloc(4096) for _ in range(40_000)]   # ~160 MB of small blocks in the heap
    for b in blocks:
        ctypes.memset(b, 1, 4096)
    keep = libc.malloc(64)                                   # above them: the heap's top cannot shrink
    for b in blocks:
        libc.free(b)
    before = rss_mb()
    cache.release_free()
    after = rss_mb()
    libc.free(keep)
    assert before - after > 80, (before, after)
