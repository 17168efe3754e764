"""Engine acceptance on the three-stage demonstration DAG."""
import json
import os
import signal
import time

import pytest

BASE = "[numbers]\ncount = 20\nseed = 1\n\n[squares]\npower = 2\n"


def test_first_run_computes_all_second_nothing(demo):
    assert demo.ran(demo.cli("run")) == {"numbers", "squares", "total"}
    assert demo.ran(demo.cli("run")) == set()
    assert "up-to-date" in demo.cli("status").stdout


def test_status_shows_how_each_artifact_was_built(demo):
    demo.cli("run", "--workers", "2")
    meta = demo.meta("squares")
    peaks = meta["peak_rss_mb"]
    assert peaks["main"] > 10 and all(mb > 10 for mb in peaks["workers"])
    assert "peak_rss_mb" not in json.dumps(meta["parts"])   # provenance, never part of the key
    line = next(l for l in demo.cli("status").stdout.splitlines() if l.startswith("squares"))
    assert f"built in {meta['wall_s']:.0f} s, peak {peaks['main']:.0f} MB main" in line


def test_parameter_change_reruns_stage_and_descendants(demo):
    demo.cli("run")
    demo.manifest(BASE.replace("power = 2", "power = 3"))
    status = demo.cli("status").stdout
    assert "squares.power (2 -> 3)" in status
    assert demo.ran(demo.cli("run")) == {"squares", "total"}


def test_code_edit_reruns_importers_only(demo):
    demo.cli("run")
    lib = demo.root / "demo" / "mathlib.py"
    lib.write_text(lib.read_text().replace("x ** n", "x ** n + 1"))
    status = demo.cli("status").stdout
    assert "code changed: demo/mathlib.py" in status and "numbers  up-to-date" in status
    assert demo.ran(demo.cli("run")) == {"squares", "total"}
    # a code edit that leaves outputs byte-identical stops at the edited stage
    lib.write_text(lib.read_text() + "\n\ndef unused():\n    return 0\n")
    assert demo.ran(demo.cli("run")) == {"squares"}


def test_forced_rerun_with_identical_output_keeps_descendants_cached(demo):
    demo.cli("run")
    before = {k: v for k, v in demo.artifact_files("numbers").items() if not k.endswith("timing.txt")}
    assert demo.ran(demo.cli("run", "--force", "numbers")) == {"numbers"}  # timing.txt differs: volatile
    after = {k: v for k, v in demo.artifact_files("numbers").items() if not k.endswith("timing.txt")}
    assert after == before


def test_verify_catches_a_flipped_byte(demo):
    demo.cli("run")
    assert demo.cli("verify").returncode == 0
    target = next((demo.root / "artifacts" / "squares").glob("*/squares.json"))
    data = bytearray(target.read_bytes())
    data[3] ^= 0x01
    target.write_bytes(bytes(data))
    proc = demo.cli("verify", check=False)
    assert proc.returncode == 1 and "squares.json" in proc.stderr and "changed" in proc.stderr


def test_sigkill_mid_write_leaves_no_artifact_and_rerun_matches(demo):
    demo.cli("run")
    reference = demo.artifact_files("numbers")
    ref_key = next((demo.root / "artifacts" / "numbers").glob("*/manifest.json")).parent.name
    import shutil
    shutil.rmtree(demo.root / "artifacts")
    demo.manifest(BASE.replace("seed = 1", "seed = 1\nsleep_s = 0.2"))
    proc = demo.popen("run", "numbers")
    tmp = demo.root / "artifacts" / ".tmp"
    demo.wait_for("numbers-*/numbers.csv", under=".tmp")
    time.sleep(0.3)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not any((demo.root / "artifacts" / "numbers").glob("*/manifest.json"))
    assert any(tmp.iterdir())  # the incomplete temp dir is there, invisible to the store
    demo.manifest(BASE)
    demo.cli("run", "numbers")
    assert not any(tmp.iterdir())  # cleaned
    same = lambda files: {k: v for k, v in files.items() if not k.endswith("timing.txt")}
    assert same(demo.artifact_files("numbers")) == same(reference)
    assert next((demo.root / "artifacts" / "numbers").glob("*/manifest.json")).parent.name == ref_key


def test_dead_pid_lock_is_reclaimed_live_one_refuses(demo):
    import fcntl
    import shutil
    import socket
    import subprocess
    import sys

    def built_key(stage):
        d = next((demo.root / "artifacts" / stage).glob("*/manifest.json")).parent
        shutil.rmtree(d)  # unbuild it again, remembering its key
        return d.name

    demo.cli("run")
    numbers, squares = built_key("numbers"), built_key("squares")
    locks = demo.root / "artifacts" / ".locks"
    locks.mkdir(exist_ok=True)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    owner = {"host": socket.gethostname(), "since": "x"}
    # a lock file left by a dead process is not locked: nothing to reclaim
    (locks / f"numbers.{numbers}.lock").write_text(json.dumps(dict(owner, pid=dead.pid)))
    assert "numbers" in demo.ran(demo.cli("run", "numbers"))
    # a live holder (this process holds the flock): one clear line, nothing built
    with open(locks / f"squares.{squares}.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write(json.dumps(dict(owner, pid=os.getpid())))
        held.flush()
        proc = demo.cli("run", "--no-wait", check=False)
    assert proc.returncode == 2 and f"is being run by PID {os.getpid()}" in proc.stderr
    assert len(proc.stderr.strip().splitlines()[-1]) < 300
    assert not (demo.root / "artifacts" / "squares" / squares).exists()
    assert demo.ran(demo.cli("run")) == {"squares"}  # released when the holder closed it


def test_concurrent_runs_do_not_corrupt(demo):
    demo.manifest(BASE.replace("seed = 1", "seed = 1\nsleep_s = 0.05"))
    a, b = demo.popen("run"), demo.popen("run")
    out = [p.communicate(timeout=120) for p in (a, b)]
    assert a.returncode == 0 and b.returncode == 0, out
    assert demo.cli("verify").returncode == 0
    assert len(list((demo.root / "artifacts" / "numbers").glob("*/manifest.json"))) == 1


def test_concurrent_run_without_wait_refuses_clearly(demo):
    demo.manifest(BASE.replace("seed = 1", "seed = 1\nsleep_s = 0.1"))
    a = demo.popen("run", "numbers")
    time.sleep(1.0)
    b = demo.cli("run", "numbers", "--no-wait", check=False)
    bounded = demo.cli("run", "numbers", "--lock-wait", "0.2", check=False)
    a.communicate(timeout=120)
    assert a.returncode == 0
    assert b.returncode == 2 and "is being run by PID" in b.stderr and "drop --no-wait" in b.stderr
    assert bounded.returncode == 2 and "gave up after 0.2 s (--lock-wait)" in bounded.stderr
    assert demo.cli("verify").returncode == 0


def test_a_second_run_waits_for_the_first_by_default(demo):
    demo.manifest(BASE.replace("seed = 1", "seed = 1\nsleep_s = 0.1"))
    a = demo.popen("run", "numbers")
    demo.wait_for("numbers.*.lock")
    b = demo.cli("run", "numbers", check=False, timeout=120)
    a.communicate(timeout=120)
    assert a.returncode == 0 and b.returncode == 0, b.stderr
    assert f"waiting for PID {a.pid}" in b.stderr and "until it is done" in b.stderr
    assert f"cached (built by PID {a.pid})" in b.stderr
    assert len(list((demo.root / "artifacts" / "numbers").glob("*/manifest.json"))) == 1


def test_only_refuses_to_run_upstream(demo):
    proc = demo.cli("run", "total", "--only", check=False)
    assert proc.returncode == 2 and "upstream" in proc.stderr


@pytest.mark.slow
def test_executors_give_identical_outputs(demo):
    demo.manifest(BASE.replace("count = 20", "count = 40"))
    demo.cli("run", "--workers", "1")
    same = lambda files: {k: v for k, v in files.items() if not k.endswith("timing.txt")}
    one = same(demo.artifact_files("numbers") | demo.artifact_files("total"))
    for args in (("--workers", "2"), ("--executor", "ray", "--workers", "2")):
        demo.cli("run", "--force", "numbers", "squares", "total", *args, timeout=300)
        assert same(demo.artifact_files("numbers") | demo.artifact_files("total")) == one, args


def test_show_and_gc(demo):
    demo.cli("run")
    shown = demo.cli("show", "squares").stdout
    assert "power" in shown and "demo/mathlib.py" in shown
    demo.manifest(BASE.replace("power = 2", "power = 3"))
    demo.cli("run")
    dry = demo.cli("gc", "--dry-run").stdout
    assert dry.count("would delete") == 2  # old squares and old total
    demo.cli("gc")
    assert demo.cli("verify").returncode == 0
    assert demo.ran(demo.cli("run")) == set()
