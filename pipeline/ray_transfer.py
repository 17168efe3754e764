"""Items on cluster nodes that do not see the artifact store: their files travel through Ray's object store.

Items name the files they read and the folders they write by absolute path under the store. On the
driver, `Shipment.prepare(item)` finds every such path in the item (strings and `Path`s, inside dicts,
lists, tuples and dataclasses), packs each existing file or folder once per map call into the object
store and hands the item out unchanged with the list of what to unpack. On the node, `run_shipped`
unpacks them under a temporary root that mirrors the store (each pack is unpacked once per worker
process and hard-linked into the item's root), rewrites the store's prefix in the item to that root,
runs the item, and sends back its result (the prefix written back) with every file that is new or
changed under the root. The driver writes those files at their paths in the store, so the stage's
outputs land where a local worker would have written them. A worker's folders carry its pid; the first
item a worker runs removes those of workers that are gone (Ray kills workers without exit hooks).

Paths outside the store (the code, data files named by absolute path) are not shipped: those must
exist on every node.
"""
from __future__ import annotations

import atexit
import dataclasses
import hashlib
import os
import re
import shutil
import tempfile
from pathlib import Path, PurePath
from typing import Any, Callable

MODES = ("auto", "shared", "transfer")


def rewrite(value: Any, old: str, new: str) -> Any:
    """`value` with every path string or Path at or under `old` moved to `new`."""
    if isinstance(value, str):
        if value == old or value.startswith(old + os.sep):
            return new + value[len(old):]
        return value
    if isinstance(value, PurePath):
        text = str(value)
        moved = rewrite(text, old, new)
        return type(value)(moved) if moved is not text else value
    if isinstance(value, dict):
        return {rewrite(k, old, new): rewrite(v, old, new) for k, v in value.items()}
    if isinstance(value, list):
        return [rewrite(v, old, new) for v in value]
    if isinstance(value, tuple):
        moved = [rewrite(v, old, new) for v in value]
        return type(value)(*moved) if hasattr(value, "_fields") else tuple(moved)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        changes = {f.name: rewrite(getattr(value, f.name), old, new) for f in dataclasses.fields(value) if f.init}
        return dataclasses.replace(value, **changes)
    return value


def store_paths(value: Any, root: str) -> set[str]:
    """Every path string at or under `root` that `value` holds (as `rewrite` walks it)."""
    found: set[str] = set()

    def walk(v):
        if isinstance(v, (str, PurePath)):
            text = str(v)
            if text == root or text.startswith(root + os.sep):
                found.add(text)
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(k)
                walk(x)
        elif isinstance(v, (list, tuple)):
            for x in v:
                walk(x)
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            for f in dataclasses.fields(v):
                walk(getattr(v, f.name))

    walk(value)
    return found


def pack(path: Path, base: Path) -> dict[str, bytes]:
    """{path relative to `base`: bytes} of the file `path`, or of every file under the folder `path`."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {p.relative_to(base).as_posix(): p.read_bytes() for p in files}


def digest(files: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for rel in sorted(files):
        h.update(rel.encode() + b"\0" + hashlib.sha256(files[rel]).digest())
    return h.hexdigest()


class Shipment:
    """The driver's side for one map call: each store path is packed and put once."""

    def __init__(self, store: Path, put: Callable[[Any], Any]):
        self.store = Path(os.path.abspath(store))   # as the items spell it (the engine's paths, not resolved)
        self.root = str(self.store)
        self.put = put
        self._packed: dict[str, tuple] = {}
        self.bytes_out = 0      # packed into the object store (once per path per map call)
        self.bytes_in = 0       # written back into the store

    def prepare(self, item) -> list[tuple]:
        """[(path relative to the store, kind, pack digest, object ref)] of the store paths `item` names:
        kind "dir" or "file" (packed), or "absent" (an output yet to be written: nothing to ship)."""
        out = []
        for text in sorted(store_paths(item, self.root)):
            if text not in self._packed:
                p, rel = Path(text), os.path.relpath(text, self.root)
                if not p.exists():
                    self._packed[text] = (rel, "absent", "", None)
                else:
                    files = pack(p, self.store)
                    self.bytes_out += sum(len(b) for b in files.values())
                    self._packed[text] = (rel, "dir" if p.is_dir() else "file", digest(files), self.put(files))
            out.append(self._packed[text])
        return out

    def receive(self, files: dict[str, bytes]) -> None:
        """Write what an item produced at its paths in the store (each file via a temp name and rename)."""
        for rel, data in files.items():
            dst = (self.store / rel).resolve()
            if not dst.is_relative_to(self.store):
                raise ValueError(f"ray: a shipped item returned {rel!r}, outside the artifact store")
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = dst.with_name(f".{dst.name}.ship-{os.getpid()}")
            tmp.write_bytes(data)
            os.replace(tmp, dst)
            self.bytes_in += len(data)


_UNPACKED: dict[str, Path] = {}   # pack digest -> its unpacked copy in this worker process
_SWEPT: list[bool] = []
_OWNED = re.compile(r"^ulap-(?:ship|item)-(\d+)-")   # this module's temporary folders, by owner pid


@atexit.register
def _remove_unpacked() -> None:
    for where in _UNPACKED.values():
        shutil.rmtree(where, ignore_errors=True)


def sweep_dead(tmp: str | None = None) -> list[Path]:
    """Remove the temporary folders of workers that are gone (a worker Ray kills runs no exit hook);
    returns what was removed. A folder whose owner is alive, or belongs to another user, stays."""
    removed = []
    root = Path(tmp or tempfile.gettempdir())
    for p in root.glob("ulap-*-*"):
        m = _OWNED.match(p.name)
        if not m or not p.is_dir() or int(m.group(1)) == os.getpid():
            continue
        try:
            os.kill(int(m.group(1)), 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
        except PermissionError:   # alive, another user's
            pass
    return removed


def _sweep_once() -> None:
    if not _SWEPT:
        _SWEPT.append(True)
        sweep_dead()


def _unpacked(dig: str, ref, get: Callable[[Any], dict[str, bytes]]) -> Path:
    if dig not in _UNPACKED or not _UNPACKED[dig].is_dir():
        where = Path(tempfile.mkdtemp(prefix=f"ulap-ship-{os.getpid()}-{dig[:12]}-"))
        for rel, data in get(ref).items():
            (where / rel).parent.mkdir(parents=True, exist_ok=True)
            (where / rel).write_bytes(data)
        _UNPACKED[dig] = where
    return _UNPACKED[dig]


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {p.relative_to(root).as_posix(): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in root.rglob("*") if p.is_file()}


def run_shipped(fn, item, store: str, packs: list[tuple], get: Callable[[Any], dict[str, bytes]]):
    """On a node: `fn(item)` against a private copy of the store paths it names; returns (result, {path
    relative to the store: bytes} of the files the item created or changed)."""
    _sweep_once()
    root = Path(tempfile.mkdtemp(prefix=f"ulap-item-{os.getpid()}-"))
    linked: dict[str, str] = {}   # file relative to the root -> the pack it is linked from
    try:
        for rel, kind, dig, ref in packs:
            target = root / rel
            if kind == "dir":
                target.mkdir(parents=True, exist_ok=True)
            else:   # a file, or an output not written yet: its folder exists, as in the store
                target.parent.mkdir(parents=True, exist_ok=True)
            if kind == "absent":
                continue
            src = _unpacked(dig, ref, get)
            for p in src.rglob("*"):
                name = p.relative_to(src).as_posix()
                if p.is_file() and name not in linked:
                    (root / name).parent.mkdir(parents=True, exist_ok=True)
                    os.link(p, root / name)   # one unpacked copy per process, hard-linked per item
                    linked[name] = dig
        local = str(root)
        before = _snapshot(root)
        result = fn(rewrite(item, store, local))
        after = _snapshot(root)
        changed = {rel: (root / rel).read_bytes() for rel, st in after.items() if before.get(rel) != st}
        for rel in changed.keys() & linked.keys():   # written in place through its link: that copy is spoilt
            spoilt = _UNPACKED.pop(linked[rel], None)
            if spoilt is not None:
                shutil.rmtree(spoilt, ignore_errors=True)
        return rewrite(result, local, store), changed
    finally:
        shutil.rmtree(root, ignore_errors=True)
