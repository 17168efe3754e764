"""The stat cache re-hashes a file whenever any stat field of its signature moved, ctime included."""
import os
import time

from pipeline.statcache import RACY_S, StatCache


def _aged(path, text: str) -> os.stat_result:
    path.write_text(text)
    old = time.time_ns() - int(5 * RACY_S * 1e9)       # older than the racy window: cacheable
    os.utime(path, ns=(old, old))
    return os.stat(path)


def test_a_same_size_edit_with_the_mtime_set_back_is_rehashed(tmp_path):
    f = tmp_path / "data.txt"
    st = _aged(f, "aaaa")
    cache = StatCache(tmp_path / "stat.json")
    first = cache.sha256(f)
    cache.save()
    assert StatCache(tmp_path / "stat.json").lookup("files", f.resolve(), os.stat(f)) == first
    time.sleep(0.02)
    f.write_text("bbbb")                                # same size ...
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))    # ... and the mtime restored: only the ctime tells
    again = os.stat(f)
    assert (again.st_size, again.st_mtime_ns, again.st_ino) == (st.st_size, st.st_mtime_ns, st.st_ino)
    assert again.st_ctime_ns != st.st_ctime_ns
    fresh = StatCache(tmp_path / "stat.json")
    assert fresh.lookup("files", f.resolve(), again) is None
    assert fresh.sha256(f) != first


def test_an_old_format_cache_is_ignored(tmp_path):
    f = tmp_path / "data.txt"
    st = _aged(f, "aaaa")
    (tmp_path / "stat.json").write_text('{"format": 1, "files": {"%s": [%d, %d, %d, "stale"]}, "code": {}, '
                                        '"dists": {}}' % (f.resolve(), st.st_size, st.st_mtime_ns, st.st_ino))
    assert StatCache(tmp_path / "stat.json").sha256(f) != "stale"
