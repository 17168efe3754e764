"""Artifact store: artifacts/<stage>/<key[:16]>/ with outputs and manifest.json.

Stages write into artifacts/.tmp/<stage>-<key16>-<host>-<pid>/ while holding the (stage, key)
lock; files are fsynced and the directory is renamed into place only after the checks pass, so a
crash never leaves a visible artifact. manifest.json records every output's sha256 and size and
hashes itself (`self_sha256`).

An artifact is only used when it is intact: manifest.json readable and self-consistent, every
recorded output present with its size and sha256 (hashes come from the stat cache, so an unchanged
file costs one stat), no unrecorded files. A damaged artifact is *invalid*: it is never read, and
the rebuild moves it to artifacts/.trash/ (emptied by `gc`) instead of deleting it.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.hashing import canonical_json, sha256_file, sha256_text
from pipeline.locks import StageLock, pid_alive
from pipeline.statcache import StatCache, safe_host

MANIFEST = "manifest.json"
_TMP = re.compile(r"^(?P<stage>.+)-(?P<key>[0-9a-f]{16})-(?P<host>[^-]+)-(?P<pid>\d+)$")
_TMP_V1 = re.compile(r"^(?P<stage>.+)-(?P<key>[0-9a-f]{16})-(?P<pid>\d+)$")   # before host names


@dataclass
class Record:
    """A published artifact as described by its manifest.json."""

    path: Path
    meta: dict

    @property
    def key(self) -> str:
        return self.meta["key"]

    @property
    def files(self) -> dict[str, str]:
        """Output hashes that downstream keys depend on (timing files excluded)."""
        skip = set(self.meta.get("volatile", ()))
        return {rel: o["sha256"] for rel, o in self.meta["outputs"].items() if rel not in skip}


class Store:
    def __init__(self, root: Path, cache: StatCache | None = None):
        self.root = Path(root)
        self.tmp = self.root / ".tmp"
        self.trash = self.root / ".trash"
        self.locks = self.root / ".locks"
        self.cache = cache or StatCache(None)

    def dir_for(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:16]

    def rel(self, path: Path) -> str:
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def rel_text(self, message: str) -> str:
        """A message with the store's absolute path shortened to a path relative to the cwd."""
        root = str(self.root)
        if not message or not self.root.is_absolute():
            return message
        short = os.path.relpath(root)
        if short.startswith(".."):
            return message
        return message.replace(root + os.sep, "" if short == "." else short + os.sep)

    # ---- temp dirs -------------------------------------------------------------------------
    def new_tmp(self, stage: str, key: str) -> Path:
        self.tmp.mkdir(parents=True, exist_ok=True)
        path = self.tmp / f"{stage}-{key[:16]}-{safe_host()}-{os.getpid()}"
        if path.exists():
            shutil.rmtree(path)
        path.mkdir()
        return path

    def clean_tmp(self) -> list[Path]:
        """Remove temp dirs of this host whose builder is gone: its pid is dead, or nobody holds the
        (stage, key) lock it was built under. Other hosts' temp dirs are left alone."""
        removed = []
        if not self.tmp.is_dir():
            return removed
        host = safe_host()
        for d in self.tmp.iterdir():
            m = _TMP.match(d.name)
            if m is None:
                m = _TMP_V1.match(d.name)
                if m is None or pid_alive(int(m["pid"])) and int(m["pid"]) != os.getpid():
                    continue
                shutil.rmtree(d, ignore_errors=True)
                removed.append(d)
                continue
            if m["host"] != host:
                continue
            pid = int(m["pid"])
            if pid == os.getpid() or not pid_alive(pid):
                shutil.rmtree(d, ignore_errors=True)
                removed.append(d)
                continue
            lock = StageLock(self.locks, m["stage"], m["key"])
            if lock.try_acquire():     # alive pid, but not building this: a leftover of a recycled pid
                try:
                    shutil.rmtree(d, ignore_errors=True)
                    removed.append(d)
                finally:
                    lock.release()
        return removed

    # ---- publish ---------------------------------------------------------------------------
    def publish(self, tmp: Path, stage: str, key: str, meta: dict) -> tuple[Record, Path | None]:
        """Move a finished temp dir into place. Returns the record and, when an invalid artifact had
        to make room, where it was moved (artifacts/.trash/...)."""
        outputs = {}
        hashes = {}
        for p in sorted(tmp.rglob("*")):
            if p.is_symlink():
                raise PipelineError(f"stage '{stage}' wrote a symlink {p.relative_to(tmp)}; outputs must be plain files")
            if p.is_file():
                rel = p.relative_to(tmp).as_posix()
                if rel == MANIFEST:
                    raise PipelineError(f"stage '{stage}' wrote a file named {MANIFEST}, which is reserved")
                _fsync(p)
                hashes[rel] = sha256_file(p)
                outputs[rel] = {"sha256": hashes[rel], "size": p.stat().st_size}
        meta = dict(meta, outputs=outputs)
        meta["self_sha256"] = self_hash(meta)
        mpath = tmp / MANIFEST
        mpath.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        _fsync(mpath)
        _fsync(tmp)
        final = self.dir_for(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        moved = None
        if final.exists():  # a forced rerun (intact: replaced) or an invalid artifact (kept in .trash)
            _, problem = self.lookup(stage, key)
            self.trash.mkdir(parents=True, exist_ok=True)
            stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
            aside = self.trash / f"{stage}-{key[:16]}-{stamp}-{safe_host()}-{os.getpid()}"
            os.rename(final, aside)
            os.rename(tmp, final)
            if problem is None:
                shutil.rmtree(aside, ignore_errors=True)
            else:
                moved = aside
        else:
            os.rename(tmp, final)
        _fsync(final.parent)
        for rel, sha in hashes.items():
            self.cache.remember(final / rel, sha)
        return Record(final, meta), moved

    # ---- read ------------------------------------------------------------------------------
    def lookup(self, stage: str, key: str) -> tuple[Record | None, str | None]:
        """(record, None) for an intact artifact; (None, None) when absent; (None, problem) when the
        artifact is invalid (the problem names the damaged file)."""
        path = self.dir_for(stage, key)
        if not path.is_dir():
            return None, None
        try:
            rec = self.read_record(path)
        except PipelineError as exc:
            return None, str(exc)
        if rec.meta.get("key") != key:
            return None, (f"{path / MANIFEST}: records key {str(rec.meta.get('key'))[:16]}…, "
                          f"expected {key[:16]}…")
        problems = integrity_problems(rec, self.cache)
        if problems:
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            return None, problems[0] + more
        return rec, None

    def load(self, stage: str, key: str) -> Record | None:
        """The intact artifact for `key`, None if absent; PipelineError naming the file if invalid."""
        rec, problem = self.lookup(stage, key)
        if problem:
            raise PipelineError(f"{problem}; `run` rebuilds it")
        return rec

    def read_record(self, path: Path) -> Record:
        mpath = path / MANIFEST
        try:
            meta = json.loads(mpath.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise PipelineError(f"{mpath}: missing (artifact directory damaged)") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise PipelineError(f"{mpath}: not valid JSON ({exc}); the artifact manifest was damaged") from None
        if not isinstance(meta, dict) or not isinstance(meta.get("outputs"), dict) or "key" not in meta:
            raise PipelineError(f"{mpath}: field 'outputs'/'key' missing; the artifact manifest was damaged")
        if meta.get("self_sha256") != self_hash(meta):
            raise PipelineError(f"{mpath}: content does not match its self_sha256 (tampered or damaged)")
        return Record(path, meta)

    def all_artifacts(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        return sorted(d for s in self.root.iterdir() if s.is_dir() and not s.name.startswith(".")
                      for d in s.iterdir() if d.is_dir())

    # ---- latest pointer per manifest (for `status` explanations and `gc --keep-latest`) ------
    def _latest_path(self, stage: str, manifest_name: str) -> Path:
        return self.root / stage / f"latest-{manifest_name}.json"

    def set_latest(self, stage: str, manifest_name: str, key: str) -> None:
        if self.latest_key(stage, manifest_name) == key:
            return
        p = self._latest_path(stage, manifest_name)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f"{p.name}.{safe_host()}-{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"key": key}))
        os.replace(tmp, p)

    def latest_key(self, stage: str, manifest_name: str) -> str | None:
        try:
            key = json.loads(self._latest_path(stage, manifest_name).read_text())["key"]
        except (OSError, json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
            return None
        return key if isinstance(key, str) else None

    def latest(self, stage: str, manifest_name: str) -> Record | None:
        key = self.latest_key(stage, manifest_name)
        if key is None:
            return None
        path = self.dir_for(stage, key)
        if not path.is_dir():
            return None
        try:
            return self.read_record(path)
        except PipelineError:
            return None

    def latest_pointers(self) -> list[tuple[str, str, str]]:
        """(stage, manifest name, key) of every latest-<manifest>.json in the store."""
        out = []
        if not self.root.is_dir():
            return out
        for s in sorted(self.root.iterdir()):
            if s.is_dir() and not s.name.startswith("."):
                for p in sorted(s.glob("latest-*.json")):
                    name = p.name[len("latest-"):-len(".json")]
                    key = self.latest_key(s.name, name)
                    if key:
                        out.append((s.name, name, key))
        return out


def self_hash(meta: dict) -> str:
    return sha256_text(canonical_json({k: v for k, v in meta.items() if k != "self_sha256"}))


def _present(root: Path) -> dict[str, os.stat_result]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for fn in filenames:
            p = os.path.join(dirpath, fn)
            try:
                st = os.lstat(p)
            except FileNotFoundError:
                continue
            out[os.path.relpath(p, root).replace(os.sep, "/")] = st
    out.pop(MANIFEST, None)
    return out


def integrity_problems(rec: Record, cache: StatCache | None = None, rehash: bool = False) -> list[str]:
    """Every recorded output present, same size and same sha256; no unrecorded files.

    Hashes come from `cache` (one stat per unchanged file); `rehash` reads every byte instead."""
    out = []
    present = _present(rec.path)
    for rel, o in rec.meta["outputs"].items():
        p = rec.path / rel
        st = present.get(rel)
        if st is None:
            out.append(f"{p}: output '{rel}' is missing")
        elif st.st_size != o.get("size"):
            out.append(f"{p}: output '{rel}' has {st.st_size} bytes, manifest.json says {o.get('size')}")
        else:
            got = sha256_file(p) if rehash or cache is None else cache.sha256(p, st)
            if got != o.get("sha256"):
                out.append(f"{p}: output '{rel}' changed (sha256 differs from manifest.json)")
    for rel in sorted(set(present) - set(rec.meta["outputs"])):
        out.append(f"{rec.path / rel}: unrecorded extra file '{rel}'")
    return out


def full_problems(rec: Record) -> list[str]:
    """Every byte re-read."""
    return integrity_problems(rec, rehash=True)


def _fsync(p: Path) -> None:
    """fsync a file or a directory (so a rename into it is durable)."""
    fd = os.open(p, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
