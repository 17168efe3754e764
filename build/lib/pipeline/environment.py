"""The software environment in a key: distributions behind imported modules, Python, env variables.

`importlib.metadata.packages_distributions()` walks every installed distribution (a few hundred ms
with a large environment), so its result is cached in the stat cache under a fingerprint of the
import path: every `sys.path` directory with its mtime, but a source checkout's own folder (installing,
removing or upgrading a distribution adds or removes a `*.dist-info` entry, which changes its directory's mtime).
"""
from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

from pipeline.hashing import sha256_text
from pipeline.statcache import StatCache

ABSENT = "absent"          # imported (perhaps under try/except ImportError) but not installed
UNPACKAGED = "unpackaged"  # importable, but not part of any installed distribution


def python_version() -> str:
    return platform.python_version()


def env_values(names) -> dict[str, str | None]:
    return {n: os.environ.get(n) for n in sorted(set(names))}


class Distributions:
    def __init__(self, cache: StatCache, project_root: Path):
        self.cache = cache
        self.project_root = os.path.abspath(project_root)
        # the code root is an installation folder (site-packages) when the project is installed from a wheel:
        # then its mtime is what changes when a distribution is added or removed
        self.installed = any(Path(self.project_root).glob("*.dist-info"))
        self._table: dict | None = None

    def fingerprint(self) -> str:
        entries = []
        for entry in sys.path:
            p = os.path.abspath(entry or ".")
            if p == self.project_root and not self.installed:
                continue   # a source checkout's own folder: its mtime moves with every edit
            try:
                entries.append([p, os.stat(p).st_mtime_ns])
            except OSError:
                entries.append([p, None])
        return sha256_text(repr((sys.version, sys.prefix, entries)))

    def table(self) -> dict:
        if self._table is None:
            fp = self.fingerprint()
            got = self.cache.get_value("dists", fp)
            if not (isinstance(got, dict) and "modules" in got and "versions" in got):
                from importlib import metadata

                modules = {k: sorted(set(v)) for k, v in metadata.packages_distributions().items()}
                versions = {}
                for dist in metadata.distributions():
                    name = dist.metadata["Name"]
                    if name and name not in versions:   # the first on sys.path is the one imported
                        versions[name] = dist.version
                got = {"modules": modules, "versions": versions}
                self.cache.put_value("dists", fp, got)
            self._table = got
        return self._table

    def for_modules(self, tops: list[str], extra: tuple[str, ...] = ()) -> dict[str, str]:
        """{distribution: version} for the distributions providing `tops`, plus `extra` distributions.

        A module no distribution provides is listed under its own name as 'absent' (not importable)
        or 'unpackaged' (importable from a plain directory on sys.path)."""
        out: dict[str, str] = {}
        if not tops and not extra:
            return out
        table = self.table()
        versions = {_norm(k): v for k, v in table["versions"].items()}
        for top in tops:
            dists = table["modules"].get(top)
            if dists:
                for d in dists:
                    out[d] = versions.get(_norm(d), ABSENT)
            else:
                out[f"module:{top}"] = _unpackaged_or_absent(top)
        for d in extra:
            out[d] = versions.get(_norm(d), ABSENT)
        return out


def _norm(name: str) -> str:
    return name.lower().replace("-", "_").replace(".", "_")


def _unpackaged_or_absent(top: str) -> str:
    import importlib.util

    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        spec = None
    return UNPACKAGED if spec is not None else ABSENT
