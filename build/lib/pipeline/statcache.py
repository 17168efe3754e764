"""Content hashes cached by stat (DVC style): (path, size, mtime_ns, inode, ctime_ns) -> sha256.

One JSON file in the store (`<store>/.cache/stat.json`) with namespaces:

* ``files``: absolute path -> [size, mtime_ns, inode, ctime_ns, sha256 of the content]
* ``code``:  absolute path -> [size, mtime_ns, inode, ctime_ns, {ast, imports, dynamic}] (see codehash)
* ``dists``: environment fingerprint -> {top-level module: [distributions]}, {distribution: version}

An entry is trusted only while the file's size, mtime, inode and ctime are unchanged; anything else is
re-hashed (a same-size edit whose mtime was set back still moves the ctime, which no user call can set). A file modified within the last RACY_S seconds is hashed but not cached (as git does for
"racily clean" files): a second same-size write within one mtime tick would otherwise go unseen. Saving re-reads the file, merges this process's new entries over it and replaces it
atomically (temp file + rename), so concurrent processes never see a torn file; an entry lost to a
concurrent writer only costs a re-hash later. An unreadable cache file is treated as empty.
"""
from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Any, Callable

from pipeline.hashing import sha256_file

NAMESPACES = ("files", "code", "dists")
FORMAT = 2              # 2: ctime joined the signature
RACY_S = 1.0


def _sig(st: os.stat_result) -> list[int]:
    return [st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns]


class StatCache:
    def __init__(self, path: Path | None):
        self.path = Path(path) if path is not None else None   # None: memory only
        self._data: dict[str, dict] | None = None
        self._dirty: dict[str, dict] = {ns: {} for ns in NAMESPACES}

    # ---- persistence ---------------------------------------------------------------------
    def _read_disk(self) -> dict[str, dict]:
        empty = {ns: {} for ns in NAMESPACES}
        if self.path is None:
            return empty
        try:
            raw = json.loads(self.path.read_text(encoding="utf-8"))
        except (FileNotFoundError, NotADirectoryError, json.JSONDecodeError, UnicodeDecodeError, OSError):
            return empty
        if not isinstance(raw, dict) or raw.get("format") != FORMAT:
            return empty
        return {ns: raw.get(ns) if isinstance(raw.get(ns), dict) else {} for ns in NAMESPACES}

    @property
    def data(self) -> dict[str, dict]:
        if self._data is None:
            self._data = self._read_disk()
        return self._data

    def save(self) -> None:
        """Merge this process's new entries into the file on disk (atomic replace)."""
        if self.path is None or not any(self._dirty.values()):
            return
        disk = self._read_disk()
        for ns, entries in self._dirty.items():
            disk[ns].update(entries)
        self._write(disk)
        self._dirty = {ns: {} for ns in NAMESPACES}

    def prune(self, keep: Callable[[str, str], bool]) -> int:
        """Drop entries for which keep(namespace, name) is false; returns how many were dropped."""
        if self.path is None:
            return 0
        disk = self._read_disk()
        dropped = 0
        for ns in NAMESPACES:
            for name in [n for n in disk[ns] if not keep(ns, n)]:
                del disk[ns][name]
                dropped += 1
        if dropped:
            self._write(disk)
            self._data = None
        return dropped

    def _write(self, disk: dict) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{safe_host()}-{os.getpid()}.tmp")
        body = dict(disk, format=FORMAT)
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(body, f, separators=(",", ":"), sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    # ---- generic entries keyed by a file's stat ---------------------------------------------
    def lookup(self, ns: str, path: Path, st: os.stat_result) -> Any | None:
        name = str(path)
        entry = self._dirty[ns].get(name) or self.data[ns].get(name)
        sig = _sig(st)
        if isinstance(entry, list) and len(entry) == len(sig) + 1 and entry[:len(sig)] == sig:
            return entry[-1]
        return None

    def put(self, ns: str, path: Path, st: os.stat_result, value: Any, trusted: bool = False) -> None:
        """Cache `value` for the file in state `st`; `trusted`: the caller knows nobody writes the file
        any more (a just-published output), so a recent mtime is no reason to skip it."""
        if not trusted and time.time_ns() - st.st_mtime_ns < RACY_S * 1e9:
            return
        entry = _sig(st) + [value]
        name = str(path)
        self.data[ns][name] = entry
        self._dirty[ns][name] = entry

    # ---- values not tied to a file (e.g. the installed distributions) -----------------------
    def get_value(self, ns: str, name: str) -> Any | None:
        return self._dirty[ns].get(name) or self.data[ns].get(name)

    def put_value(self, ns: str, name: str, value: Any) -> None:
        self.data[ns][name] = value
        self._dirty[ns][name] = value

    # ---- file content hashes ------------------------------------------------------------------
    def sha256(self, path: Path, st: os.stat_result | None = None) -> str:
        """sha256 of a file's content; re-hashed only when its size, mtime, inode or ctime changed."""
        path = Path(os.path.abspath(path))
        st = st or os.stat(path)
        got = self.lookup("files", path, st)
        if got is None:
            got = sha256_file(path)
            after = os.stat(path)
            if _sig(after) == _sig(st):   # not rewritten while being hashed
                self.put("files", path, st, got)
        return got

    def remember(self, path: Path, sha: str) -> None:
        """Record a hash computed elsewhere (publish hashes outputs before renaming them into place)."""
        path = Path(os.path.abspath(path))
        self.put("files", path, os.stat(path), sha, trusted=True)


def safe_host() -> str:
    """The host name restricted to characters safe in file names."""
    name = socket.gethostname() or "host"
    return "".join(c if c.isalnum() or c in "._" else "_" for c in name)
