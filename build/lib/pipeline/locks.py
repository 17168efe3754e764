"""Per-(stage, key) locks: `fcntl.flock` on an open lock file, released by the kernel when the
holder exits or dies, so a crashed run never leaves a lock to reclaim.

The holder writes its pid, host and start time into the file; that text is only read for messages.
The holder unlinks the file while still holding the lock; an acquirer that locked a file which was
unlinked (or replaced) meanwhile sees a different inode at the path and tries again, so two
processes never both believe they hold the lock.
"""
from __future__ import annotations

import fcntl
import json
import math
import os
import socket
import sys
import time
from pathlib import Path

from pipeline.errors import PipelineError

POLL_S = 0.1
NOTE_EVERY_S = 30.0   # a waiting run says it is still waiting this often


def pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def lock_path(lock_dir: Path, stage: str, key: str = "") -> Path:
    return Path(lock_dir) / (f"{stage}.{key[:16]}.lock" if key else f"{stage}.lock")


class StageLock:
    """One lock per (stage, key): two runs building the same artifact exclude each other; different
    manifests building different artifacts of one stage do not. `wait_s`: how long to wait for a live
    holder (None: until it finishes or dies, as DVC and Snakemake users expect; 0: fail at once)."""

    def __init__(self, lock_dir: Path, stage: str, key: str = "", wait_s: float | None = None, announce: bool = True):
        self.path = lock_path(lock_dir, stage, key)
        self.stage = stage
        self.wait_s = wait_s
        self.announce = announce
        self.fd: int | None = None
        self.waited = False          # another process held the lock when we first tried

    @property
    def held(self) -> bool:
        return self.fd is not None

    def owner(self) -> dict:
        try:
            got = json.loads(self.path.read_text(encoding="utf-8"))
            return got if isinstance(got, dict) else {}
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return {}

    def try_acquire(self) -> bool:
        """Take the lock if nobody holds it; never waits."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return False
            except BaseException:
                os.close(fd)
                raise
            try:
                a, b = os.fstat(fd), os.stat(self.path)
                same = (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)
            except FileNotFoundError:
                same = False
            if not same:   # the previous holder unlinked it after we opened it: start over
                os.close(fd)
                continue
            info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                               "since": time.strftime("%Y-%m-%dT%H:%M:%S")}).encode()
            os.ftruncate(fd, 0)
            os.pwrite(fd, info, 0)
            self.fd = fd
            return True

    def acquire(self) -> None:
        start = time.monotonic()
        deadline = math.inf if self.wait_s is None else start + self.wait_s
        note_at = start
        while not self.try_acquire():
            self.waited = True
            owner = self.owner()
            who = f"PID {owner.get('pid', '?')} on {owner.get('host', '?')} since {owner.get('since', '?')}"
            now = time.monotonic()
            if now >= deadline:
                hint = ("drop --no-wait to wait for it" if self.wait_s == 0
                        else f"gave up after {self.wait_s:g} s (--lock-wait); run again when it is done")
                raise PipelineError(f"{self.path}: stage '{self.stage}' is being run by {who}; {hint}")
            if self.announce and now >= note_at:
                limit = "until it is done" if self.wait_s is None else f"up to {self.wait_s:g} s"
                waited = f", {now - start:.0f} s so far" if now > start else ""
                print(f"[{self.stage}] waiting for {who} ({limit}{waited})", file=sys.stderr, flush=True)
                note_at = now + NOTE_EVERY_S
            time.sleep(min(POLL_S, max(0.0, deadline - now)))

    def release(self) -> None:
        if self.fd is not None:
            try:
                os.unlink(self.path)     # while still holding it; see the module docstring
            except FileNotFoundError:
                pass
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()
