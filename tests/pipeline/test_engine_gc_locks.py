"""gc scope and refusal; flock locks, host-named temp dirs, waiting for another builder."""
import os
import socket
import subprocess
import sys

BASE = "[numbers]\ncount = 20\nseed = 1\n\n[squares]\npower = 2\n"


def test_gc_refuses_when_any_manifest_fails_to_resolve(demo):
    demo.cli("run")
    demo.manifest(BASE.replace("power = 2", "power = 3"))
    demo.cli("run")  # the power = 2 squares/total are now unreachable
    demo.manifest("[numbers]\ncount = 'x'\n", name="broken")
    before = sorted(p.name for p in (demo.root / "artifacts" / "squares").iterdir())
    for args in (("gc",), ("gc", "--dry-run")):
        proc = demo.cli(*args, check=False)
        assert proc.returncode == 2
        line = proc.stderr.strip().splitlines()[-1]
        assert "gc: refusing to delete anything" in line and "broken.toml" in line and "numbers.count" in line
        assert "would delete" not in proc.stdout and "deleted" not in proc.stdout
    assert sorted(p.name for p in (demo.root / "artifacts" / "squares").iterdir()) == before
    (demo.root / "manifests" / "broken.toml").unlink()
    assert demo.cli("gc", "--dry-run").stdout.count("would delete") == 2


def test_gc_scope_manifest_paths_and_keep_latest(demo, tmp_path):
    demo.cli("run")
    elsewhere = tmp_path / "exp" / "elsewhere.toml"
    elsewhere.parent.mkdir()
    elsewhere.write_text(BASE.replace("power = 2", "power = 4"))
    demo.cli("run", "--manifest", str(elsewhere))
    dry = demo.cli("gc", "--dry-run").stdout
    assert dry.count("would delete") == 2  # elsewhere's squares and total: not in scope
    assert demo.cli("gc", "--dry-run", "--manifest", str(elsewhere)).stdout.count("would delete") == 0
    assert demo.cli("gc", "--dry-run", "--keep-latest").stdout.count("would delete") == 0
    assert demo.cli("gc", "--dry-run", "--workspace").stdout == dry
    assert "--keep-latest" in demo.cli("gc", "--help").stdout
    demo.cli("gc", "--manifest", str(elsewhere))
    assert demo.ran(demo.cli("run", "--manifest", str(elsewhere))) == set()


def test_non_manifest_toml_is_skipped(demo):
    demo.cli("run")
    assert (demo.root / "manifests" / "prices.toml").is_file()  # not an experiment manifest (App.manifest_exclude)
    assert demo.cli("gc", "--dry-run").returncode == 0
    proc = demo.cli("run", "--manifest", "bsae", check=False)
    assert "did you mean 'base'" in proc.stderr and "known: base" in proc.stderr and "prices" not in proc.stderr
    proc = demo.cli("run", "--manifest", "prices", check=False)
    assert proc.returncode == 2 and "'prices' is not an experiment manifest" in proc.stderr


def test_gc_keeps_current_artifacts_when_a_manifest_json_is_damaged(demo):
    demo.cli("run")
    m = demo.artifact_dir("numbers") / "manifest.json"
    m.write_text(m.read_text()[:-20])  # truncated: unreadable, so downstream keys cannot be computed
    proc = demo.cli("gc", "--dry-run")
    assert "would delete" not in proc.stdout, proc.stdout
    assert "kept squares/" in proc.stderr
    demo.cli("gc")
    assert demo.ran(demo.cli("run")) == {"numbers"}  # rebuilt; squares and total were kept and still match
    assert demo.cli("verify").returncode == 0


def test_gc_empties_trash(demo):
    demo.cli("run")
    with open(demo.artifact_dir("total") / "total.txt", "ab") as f:
        f.write(b"!")
    demo.cli("run")
    trash = demo.root / "artifacts" / ".trash"
    (aside,) = list(trash.iterdir())
    assert f"would delete {aside}" in demo.cli("gc", "--dry-run").stdout
    demo.cli("gc")
    assert not any(trash.iterdir())


def test_waiting_process_reports_cached_built_by_other(demo):
    demo.manifest(BASE.replace("seed = 1", "seed = 1\nsleep_s = 0.05"))
    a, b = demo.popen("run"), demo.popen("run")
    out = {p.pid: p.communicate(timeout=120) for p in (a, b)}
    assert a.returncode == 0 and b.returncode == 0, out
    ran = {pid: {l.split()[0].strip("[]") for l in err.splitlines() if " ran " in l} for pid, (_, err) in out.items()}
    assert sorted(s for v in ran.values() for s in v) == ["numbers", "squares", "total"]  # each built once
    waited = [(pid, err) for pid, (_, err) in out.items() if "cached (built by PID" in err]
    assert waited, out
    pid, err = waited[0]
    other = next(p for p in out if p != pid)
    assert f"cached (built by PID {other})" in err
    summary = err.strip().splitlines()[-1]
    assert summary.startswith(f"run: {len(ran[pid])} ran, {3 - len(ran[pid])} cached")
    assert demo.cli("verify").returncode == 0


def test_temp_dirs_carry_host_and_only_dead_local_ones_are_reclaimed(demo):
    demo.cli("run")
    tmp = demo.root / "artifacts" / ".tmp"
    tmp.mkdir(exist_ok=True)
    host = "".join(c if c.isalnum() or c in "._" else "_" for c in socket.gethostname())
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    key = "0123456789abcdef"
    mine_dead = tmp / f"numbers-{key}-{host}-{dead.pid}"
    mine_unlocked = tmp / f"numbers-{key}-{host}-{os.getpid()}"  # a live pid that holds no lock for it
    other_host = tmp / f"numbers-{key}-otherhost-{dead.pid}"
    for d in (mine_dead, mine_unlocked, other_host):
        d.mkdir()
    demo.cli("run")
    assert not mine_dead.exists() and not mine_unlocked.exists()
    assert other_host.exists()  # another machine's build on a shared store: not ours to judge


def test_killed_builder_leaves_no_lock(demo):
    import signal
    import time

    demo.manifest(BASE.replace("seed = 1", "seed = 1\nsleep_s = 0.2"))
    proc = demo.popen("run", "numbers")
    demo.wait_for("numbers.*.lock")
    assert "is being run by PID" in demo.cli("run", "numbers", "--no-wait", check=False).stderr
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert demo.ran(demo.cli("run", "numbers")) == {"numbers"}  # the kernel released the flock


def test_lock_wait_and_workers_must_be_finite_and_in_range(demo):
    demo.manifest(BASE)
    for args in (("--lock-wait", "nan"), ("--lock-wait", "inf"), ("--lock-wait", "-1"), ("--workers", "0"),
                 ("--no-wait", "--lock-wait", "5")):
        proc = demo.cli("run", *args, check=False, timeout=30)
        assert proc.returncode == 2 and f"{args[-2]}: expected" in proc.stderr, (args, proc.stderr)
    assert not (demo.root / "artifacts" / "numbers").exists()   # nothing ran
