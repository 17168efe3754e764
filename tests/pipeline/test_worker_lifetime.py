"""Warm worker processes die with the run that started them, however it dies (here: SIGKILL)."""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

SCRIPT = """
import os, sys, time
sys.path.insert(0, {root!r})
from pipeline.executors import Executor

def pid(_):
    time.sleep(0.2)
    return os.getpid()

if __name__ == "__main__":
    ex = Executor("local", workers=2)
    pids = sorted(set(ex.map(pid, list(range(8)))))
    print(" ".join(map(str, pids)), flush=True)
    time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:   # a zombie waiting for a reaper is dead too
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_workers_exit_within_seconds_of_a_killed_parent(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(SCRIPT.format(root=str(Path(__file__).resolve().parents[2])))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        workers = [int(p) for p in proc.stdout.readline().split()]
        assert workers and all(_alive(p) for p in workers)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.time() + 5
        while time.time() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.1)
        assert not any(_alive(p) for p in workers), "a worker outlived its killed parent by 5 s"
    finally:
        if proc.poll() is None:
            proc.kill()
