"""What an application hands the engine."""
from __future__ import annotations

import difflib
import fnmatch
import heapq
import os
import sys
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable

from pipeline.codehash import CodeIndex
from pipeline.environment import Distributions
from pipeline.errors import PipelineError
from pipeline.params import field_annotation
from pipeline.stage import Stage
from pipeline.statcache import StatCache

# Bump whenever engine code changes how keys are computed or what an artifact contains
# (tests/pipeline/test_engine_format.py pins the source that does so).
ENGINE_FORMAT = 4


def instance_name(stage: str, variant: str = "") -> str:
    """"train" for the base manifest, "train:no_state_mlp" for a variant."""
    return f"{stage}:{variant}" if variant else stage


@dataclass(frozen=True)
class Instance:
    """One node of the run graph: a stage under the base manifest or one of its variants.

    `inputs` pairs each input's label (what the stage reads with ctx.input and what enters the key:
    the dep's stage name, so an instance whose inputs and parameters equal the base's gets the base's
    key and shares its artifact; for deps_all_variants the dep's instance name) with the instance
    that provides it."""
    name: str
    stage: str
    variant: str                                 # "" = the base manifest
    inputs: tuple[tuple[str, str], ...]          # (label, instance name)
    after: tuple[str, ...] = ()                  # order-only: instances run first, never read

    @property
    def deps(self) -> tuple[str, ...]:
        return tuple(i for _, i in self.inputs) + self.after


@dataclass
class App:
    name: str
    root: Path                              # code root: the folder holding `packages` (a checkout or site-packages)
    stages: list[Stage]
    schema: type                            # pydantic model of a manifest
    packages: tuple[str, ...]               # top-level project packages followed by the code hash
    versions_of: tuple[str, ...] = ()       # distributions whose versions enter every key (besides the
                                            # ones behind each stage's third-party imports)
    project: Path | None = None             # project root (the user's manifests, store, reports); default: root
    store_dir: Path | None = None           # default: <project>/artifacts
    manifests_dir: Path | None = None       # default: <project>/manifests
    reports_dir: Path | None = None         # default: <project>/reports
    default_manifest: str = "default"
    tools: dict[str, tuple[str, Callable[[list[str]], int]]] = field(default_factory=dict)
    file_checks: dict[str, Callable[[Path], None]] = field(default_factory=dict)  # suffix -> raises ValueError
    env_keys: tuple[str, ...] = ()          # environment variables whose values enter every key
    canonicalize: Callable[[str, Any], Any] | None = None  # (dotted key, value) -> value hashed and passed
    manifest_exclude: tuple[str, ...] = ()  # fnmatch patterns of TOML stems in manifests_dir that are not manifests
    dynamic_imports: dict[str, tuple[str, ...]] = field(default_factory=dict)  # module -> modules it may load
    instance_groups: tuple[str, ...] = ("variants",)   # manifest tables [<group>.NAME] run as instances
    worker_release: str = ""                # "module:function" a process calls when a new stage's items reach it
                                            # (drops the per-process resources of the last one; executors.py)

    def __post_init__(self):
        self.root = Path(self.root)
        self.project = Path(self.project or self.root)
        self.store_dir = Path(self.store_dir or self.project / "artifacts")
        self.manifests_dir = Path(self.manifests_dir or self.project / "manifests")
        self.reports_dir = Path(self.reports_dir or self.project / "reports")
        names = [s.name for s in self.stages]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate stage names in {names}")
        for s in self.stages:
            for d in s.all_deps:
                if d not in names:
                    raise ValueError(f"stage '{s.name}' depends on unknown stage '{d}'")
        self.order  # raises on cycles
        for s in self.stages:
            for k in s.keys:
                try:
                    field_annotation(self.schema, k)
                except KeyError as exc:
                    raise ValueError(f"stage '{s.name}' declares parameter '{k}', but the manifest schema "
                                     f"{getattr(self.schema, '__name__', self.schema)} has no key '{exc.args[0]}'") from None

    @cached_property
    def by_name(self) -> dict[str, Stage]:
        return {s.name: s for s in self.stages}

    @cached_property
    def order(self) -> list[str]:
        """Topological order, stable with respect to declaration order."""
        out: list[str] = []
        state: dict[str, int] = {}

        def visit(n: str, path: tuple):
            if state.get(n) == 2:
                return
            if state.get(n) == 1:
                raise ValueError(f"stage cycle: {' -> '.join(path + (n,))}")
            state[n] = 1
            for d in self.by_name[n].all_deps:
                visit(d, path + (n,))
            state[n] = 2
            out.append(n)

        for s in self.stages:
            visit(s.name, ())
        return out

    @cached_property
    def cache(self) -> StatCache:
        """(path, size, mtime_ns, inode) -> content hash, shared by every process using this store."""
        return StatCache(self.store_dir / ".cache" / "stat.json")

    @cached_property
    def code(self) -> CodeIndex:
        return CodeIndex(self.root, self.packages, self.cache, self.dynamic_imports)

    @cached_property
    def distributions(self) -> Distributions:
        return Distributions(self.cache, self.root)

    def versions(self, stage: str) -> dict[str, str]:
        """{distribution: version} for the stage's third-party imports plus `versions_of`."""
        return self.distributions.for_modules(self.code.third_party(self.stage(stage).module), self.versions_of)

    def data_path(self, raw) -> Path:
        """A data file named in the parameters: absolute as given; a relative one under the project, or,
        where the project has no such file, under the code root (the defaults that ship with the code)."""
        p = Path(os.path.expanduser(str(raw)))
        if p.is_absolute():
            return p
        mine = self.project / p
        return mine if mine.exists() or not (self.root / p).exists() else self.root / p

    def portable_label(self, path) -> str:
        """A label that does not depend on where the project, the code or the environment lives, so a
        source checkout and a wheel installation give one key: a file of the code's own packages relative
        to the code root; else relative to the deepest import-path entry holding it (other than the project
        folder: an installed distribution's data); else relative to the project; else the absolute path."""
        ap = os.path.abspath(path)
        code, project = os.path.abspath(self.root), os.path.abspath(self.project)
        if ap.startswith(code + os.sep) and os.path.relpath(ap, code).split(os.sep)[0] in self.packages:
            return os.path.relpath(ap, code).replace(os.sep, "/")
        best = ""
        for entry in sys.path:
            e = os.path.abspath(entry or ".")
            if e != project and ap.startswith(e + os.sep) and len(e) > len(best):
                best = e
        if best:
            return "sys.path:" + os.path.relpath(ap, best).replace(os.sep, "/")
        for home in (project, code):
            if ap.startswith(home + os.sep):
                return os.path.relpath(ap, home).replace(os.sep, "/")
        return ap

    # ---- manifests ---------------------------------------------------------------------------
    def is_manifest_name(self, stem: str) -> bool:
        return not any(fnmatch.fnmatchcase(stem, pat) for pat in self.manifest_exclude)

    def manifest_paths(self) -> list[Path]:
        """Experiment manifests: top-level *.toml in manifests_dir, minus `manifest_exclude`."""
        if not self.manifests_dir.is_dir():
            return []
        return sorted(p for p in self.manifests_dir.glob("*.toml") if self.is_manifest_name(p.stem))

    def load_manifest(self, name_or_path: str):
        from pipeline.manifest import load_manifest

        return load_manifest(name_or_path, self.manifests_dir, self.schema, exclude=self.manifest_exclude,
                             groups=self.instance_groups)

    def stage(self, name: str) -> Stage:
        if name not in self.by_name:
            hint = difflib.get_close_matches(name, list(self.by_name), n=1)
            tip = f" (did you mean '{hint[0]}'?)" if hint else ""
            raise PipelineError(f"unknown stage '{name}'{tip}; stages: {', '.join(self.order)}")
        return self.by_name[name]

    def upstream(self, names: list[str]) -> list[str]:
        """`names` and all their ancestors, in topological order."""
        need: set[str] = set()
        todo = list(names)
        while todo:
            n = todo.pop()
            if n not in need:
                need.add(n)
                todo.extend(self.stage(n).all_deps)
        return [n for n in self.order if n in need]

    def downstream(self, name: str) -> list[str]:
        out = {name}
        for n in self.order:
            if any(d in out for d in self.by_name[n].all_deps):
                out.add(n)
        return [n for n in self.order if n in out]

    # ---- instances (variants) ----------------------------------------------------------------
    def instances(self, variants=()) -> list[Instance]:
        """Every instance for a manifest with these variants ({name: group}, or names of the group
        "variants"), in a topological order: the base instances in stage order, then each variant's,
        then the gathering stages (which have one instance each, gathering the base and the variants
        of the groups they gather; an instance depending on a gathering stage uses that one)."""
        groups = dict(variants) if isinstance(variants, dict) else {v: "variants" for v in variants}
        variants = tuple(groups)
        nodes: dict[str, Instance] = {}
        rank: dict[str, tuple[int, int]] = {}
        index = {n: i for i, n in enumerate(self.order)}
        for g, v in enumerate(("",) + variants):
            for n in self.order:
                s = self.by_name[n]
                if s.gathers and v:
                    continue
                ins = [(d, instance_name(d, "" if self.by_name[d].gathers else v)) for d in s.deps]
                gathered = ("",) + tuple(w for w in variants if s.gathers_group(groups[w]))
                for d in s.deps_all_variants:
                    ds = self.by_name[d]
                    ins += [(d, d)] if ds.gathers else [(instance_name(d, w),) * 2 for w in gathered]
                after = tuple(instance_name(d, "" if self.by_name[d].gathers else v) for d in s.after)
                inst = Instance(instance_name(n, v), n, v, tuple(ins), after)
                nodes[inst.name] = inst
                rank[inst.name] = (len(variants) + 1 if s.gathers else g, index[n])
        # Kahn's algorithm, always taking the ready instance of the smallest (group, stage index)
        waiting = {n: set(i.deps) for n, i in nodes.items()}
        users: dict[str, list[str]] = {n: [] for n in nodes}
        for n, i in nodes.items():
            for d in i.deps:
                users[d].append(n)
        ready = [(rank[n], n) for n, w in waiting.items() if not w]
        heapq.heapify(ready)
        out = []
        while ready:
            _, n = heapq.heappop(ready)
            out.append(nodes[n])
            for u in users[n]:
                waiting[u].discard(n)
                if not waiting[u]:
                    heapq.heappush(ready, (rank[u], u))
        return out
