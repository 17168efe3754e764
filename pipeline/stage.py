"""What a stage is, and the context it runs in."""
from __future__ import annotations

import fnmatch
import importlib
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from pipeline.errors import CheckFailed, PipelineError
from pipeline.hashing import canonical_json, sha256_text
from pipeline.params import normalize_keys


def declared(rel: str, patterns) -> bool:
    """Whether the artifact-relative path `rel` matches one of the output patterns."""
    return any(fnmatch.fnmatchcase(rel, pat) for pat in patterns)


def check_outputs(stage: str, files: list[str], outputs, optional) -> None:
    """One-line errors for a written file no pattern declares and a required output never written."""
    if not outputs and not optional:
        return
    for rel in sorted(files):
        if not declared(rel, (*outputs, *optional)):
            raise PipelineError(f"stage '{stage}' wrote '{rel}', which it does not declare (Stage outputs)")
    for pat in outputs:
        if not any(fnmatch.fnmatchcase(rel, pat) for rel in files):
            raise PipelineError(f"stage '{stage}' did not write its declared output '{pat}'")


@dataclass(frozen=True)
class Stage:
    """A node of the DAG.

    `run(ctx)` writes the outputs into `ctx.out`. Its module (and everything that module imports
    from the project) is the stage's code. `run` may be a function or its "module:function" name:
    a named entry is imported only when the stage executes, so `status` never imports stage code.

    Parameters: `params` lists the dotted manifest keys the stage reads ("collect.policy"; a key
    naming a table covers its whole subtree); `sections` is shorthand for whole top-level tables.
    Only these values enter the key, and only these are readable in `ctx.params`.

    Data: every `pipeline.DataPath` field inside the declared parameters enters the key by content;
    `data_paths(params)` adds files or directories the stage reads that no manifest field names
    (relative to the app root, or absolute, e.g. weights inside site-packages). `data_files` is the
    older name of the same hook.

    `env_keys` adds environment variables to the app's `env_keys` for this stage's key.
    `reads_manifest_name`: the manifest's name enters the key and `ctx.manifest.name` is readable.

    Variants (pipeline/manifest.py): every stage runs once per variant of the manifest, as instance
    `name:VARIANT` reading that variant's parameters and its deps' instances of the same variant.
    `deps_all_variants` makes a *gathering* stage instead: it has one instance, which consumes the
    base and every variant instance of each stage named there (`ctx.instances(dep)`), and the
    variants' overrides (`ctx.variant_overrides`) enter its key. `gather_groups` limits it to the
    instances of those manifest groups (e.g. ("benchmarks",)); empty gathers every group. A stage named
    in both `deps` and `deps_all_variants` is an error.

    `after` names order-only dependencies: they run (and must pass their checks) before this stage, but
    their content never enters its key and the stage cannot read them (e.g. encode waits for the
    initial-state audit, yet its features do not depend on the eval states).

    Outputs: `outputs` names the files the stage writes (paths relative to its artifact, `*` matching
    any run of characters, "/" included; e.g. "episodes/*.mcap"), each of which must be written at
    least once; `optional_outputs` those it writes only in some configurations. With either declared,
    the engine refuses a file the stage wrote but did not declare, and a declared output it did not
    write, and `ctx.output(rel)` refuses an undeclared name before anything is written.
    """

    name: str
    run: Callable[["Context"], None] | str
    deps: tuple[str, ...] = ()
    sections: tuple[str, ...] = ()
    description: str = ""
    export: Callable[[Path, Path], None] | None = None  # (artifact dir, reports/<manifest>/) after success
    data_files: Callable[[Any], list] | None = None      # older name of data_paths
    params: tuple[str, ...] = ()
    data_paths: Callable[[Any], list] | None = None
    env_keys: tuple[str, ...] = ()
    reads_manifest_name: bool = False
    deps_all_variants: tuple[str, ...] = ()
    gather_groups: tuple[str, ...] = ()
    after: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    optional_outputs: tuple[str, ...] = ()

    def __post_init__(self):
        for f in ("deps", "sections", "params", "env_keys", "deps_all_variants", "gather_groups", "after",
                  "outputs", "optional_outputs"):
            v = getattr(self, f)
            if isinstance(v, str):
                raise ValueError(f"stage '{self.name}': {f} must be a tuple of strings, got the string {v!r}")
            object.__setattr__(self, f, tuple(v))
        normalize_keys(self.params + self.sections)   # raises ValueError on a malformed key
        both = sorted(set(self.deps) & set(self.deps_all_variants))
        if both:
            raise ValueError(f"stage '{self.name}': {both[0]!r} is in both deps and deps_all_variants")
        both = sorted(set(self.after) & set(self.deps + self.deps_all_variants))
        if both:
            raise ValueError(f"stage '{self.name}': {both[0]!r} is both a dependency and an order-only `after`")
        if self.gather_groups and not self.deps_all_variants:
            raise ValueError(f"stage '{self.name}': gather_groups needs deps_all_variants")
        if isinstance(self.run, str):
            module, sep, func = self.run.partition(":")
            if not sep or not module or not func.isidentifier():
                raise ValueError(f"stage '{self.name}': run {self.run!r}: expected 'package.module:function'")
        elif not (hasattr(self.run, "__module__") and hasattr(self.run, "__qualname__")):
            raise ValueError(f"stage '{self.name}': run must be a plain function (its module and name enter the key)")

    @property
    def module(self) -> str:
        return self.run.partition(":")[0] if isinstance(self.run, str) else self.run.__module__

    @property
    def entry(self) -> str:
        return self.run if isinstance(self.run, str) else f"{self.run.__module__}:{self.run.__qualname__}"

    def function(self) -> Callable[["Context"], None]:
        """The stage function (a named entry is imported here, on first use)."""
        if not isinstance(self.run, str):
            return self.run
        module, _, func = self.run.partition(":")
        try:
            return getattr(importlib.import_module(module), func)
        except (ImportError, AttributeError) as exc:
            raise PipelineError(f"stage '{self.name}': cannot load {self.run} ({exc})") from None

    @property
    def gathers(self) -> bool:
        """One instance consuming every variant of `deps_all_variants` (never instantiated per variant)."""
        return bool(self.deps_all_variants)

    @property
    def all_deps(self) -> tuple[str, ...]:
        """Everything that runs before this stage (order-only `after` included)."""
        return self.deps + self.deps_all_variants + self.after

    def gathers_group(self, group: str) -> bool:
        return self.gathers and (not self.gather_groups or group in self.gather_groups)

    @property
    def keys(self) -> tuple[str, ...]:
        """Declared parameter keys, normalized ("a" covers "a.b")."""
        return normalize_keys(self.params + self.sections)

    def data_hooks(self) -> list[Callable]:
        return [h for h in (self.data_paths, self.data_files) if h is not None]


@dataclass
class InputArtifact:
    stage: str
    key: str
    path: Path
    files: dict[str, str]          # relative path -> sha256 (volatile files excluded)
    counts: dict[str, Any]
    volatile: frozenset = frozenset()

    @property
    def content_id(self) -> str:
        """16 hex digits naming the artifact's non-volatile content, which is what a downstream key
        depends on. What an output cites of an input: its `key` can change while the content (and
        so the citing artifact's own key) stays the same."""
        return sha256_text(canonical_json(self.files))[:16]

    def file(self, rel: str) -> Path:
        if rel in self.volatile:
            raise PipelineError(f"{self.path}: '{rel}' is a timing file of '{self.stage}', not an input")
        if rel not in self.files:
            raise PipelineError(f"{self.path}: artifact of '{self.stage}' has no output '{rel}'")
        return self.path / rel


class ManifestGuard:
    """`ctx.manifest`: everything a stage reads must be in its key, so only the manifest's name is
    readable, and only by a stage declared with `reads_manifest_name=True`."""

    def __init__(self, manifest, stage: str, name_allowed: bool):
        self._manifest, self._stage, self._name_allowed = manifest, stage, name_allowed

    @property
    def name(self) -> str:
        if not self._name_allowed:
            raise PipelineError(f"stage '{self._stage}' read the manifest name, which is not in its key; "
                                f"declare Stage(..., reads_manifest_name=True)")
        return self._manifest.name

    def __getattr__(self, attr):
        if attr.startswith("_"):
            raise AttributeError(attr)
        raise PipelineError(f"stage '{self._stage}' read ctx.manifest.{attr}; a stage reads parameters only through "
                            f"ctx.params (declare them in Stage.params)")


@dataclass
class Context:
    stage: str
    out: Path
    params: Any                     # pipeline.params.ParamView: declared keys only, read-only
    manifest: Any                   # ManifestGuard
    inputs: dict[str, InputArtifact]
    mapper: Callable                # (fn, items, desc[, fresh=True][, retire=True]) -> list
    key: str = ""
    root: Path = Path(".")           # project root: data files named in params are relative to it
    resolve: Callable | None = None  # App.data_path: a relative data file under the project, else the code's
    counts: dict[str, Any] = field(default_factory=dict)
    checks: list[dict] = field(default_factory=list)
    volatile: set[str] = field(default_factory=set)
    variant: str = ""                # the variant this instance runs ("" = the base manifest)
    variant_overrides: dict[str, dict] = field(default_factory=dict)  # gathering stages: {variant: {dotted: value}}
    gathered: tuple[str, ...] = ()   # Stage.deps_all_variants
    declared: tuple[str, ...] = ()   # Stage.outputs + optional_outputs (empty: undeclared, anything goes)
    streamer: Callable | None = None  # (fn, items, desc[, fresh=True][, retire=True]) -> (index, result) as they finish; None: mapper's

    def data_path(self, rel) -> Path:
        """The file a parameter names: absolute as given, else under the project root, falling back to the
        copy that ships with the code (e.g. a packaged table left at its default)."""
        return self.resolve(rel) if self.resolve else self.root / rel

    def output(self, rel: str) -> Path:
        """The path to write the declared output `rel` to (its folder created)."""
        if self.declared and not declared(rel, self.declared):
            raise PipelineError(f"stage '{self.stage}': output '{rel}' is not declared (Stage outputs)")
        path = self.out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def output_dir(self, rel: str) -> Path:
        """The folder `rel` (created) for outputs declared under it, e.g. "figures" for "figures/*"."""
        if self.declared and not any(pat.startswith(rel.rstrip("/") + "/") for pat in self.declared):
            raise PipelineError(f"stage '{self.stage}': no output is declared under '{rel}/' (Stage outputs)")
        path = self.out / rel
        path.mkdir(parents=True, exist_ok=True)
        return path

    def mark_volatile(self, rel: str) -> None:
        """A timing file: verified like any output, but left out of downstream keys (and unreadable as an
        input), so wall-clock noise never invalidates what depends on this artifact."""
        self.volatile.add(rel)

    def input(self, name: str) -> InputArtifact:
        if name not in self.inputs:
            raise PipelineError(f"stage '{self.stage}' did not declare input '{name}'")
        return self.inputs[name]

    def instances(self, dep: str) -> dict[str, InputArtifact]:
        """A gathering stage's inputs from stage `dep`: {"" (the base manifest) or variant name: artifact},
        base first, then the variants in manifest order."""
        if dep not in self.gathered:
            raise PipelineError(f"stage '{self.stage}' reads every instance of '{dep}', which is not in its "
                                f"deps_all_variants")
        return {k.partition(":")[2]: a for k, a in self.inputs.items() if k == dep or k.startswith(dep + ":")}

    def map(self, fn, items: list, desc: str = "items", group=None, fresh: bool = False,
            retire: bool = False) -> list:
        """Fan out `fn` over plain-data items on the run's executor; results in item order. `group(item)`:
        items with equal groups are handed out one after another (stable), so a worker that holds one
        group's resources at a time (e.g. one simulator per task) builds each once, not once per item.
        `fresh`: the items need nothing that ran before them; they run in fresh worker processes.
        `retire`: what the items load is wanted by nothing after them (a JavaScript engine); the worker
        processes that ran them are closed once they are done."""
        items = list(items)
        out: list = [None] * len(items)
        for i, result in self.imap_unordered(fn, items, desc, group=group, fresh=fresh, retire=retire):
            out[i] = result
        return out

    def imap_unordered(self, fn, items: list, desc: str = "items", group=None, fresh: bool = False,
                       retire: bool = False):
        """`map`'s results as (item index, result) pairs in the order the items finish: a stage that writes
        each result's file and keeps only its small row holds a few results at a time (an episode's
        frames, its features), not all, and puts the rows in item order itself."""
        items = list(items)
        order = list(range(len(items)))
        if group is not None:
            order.sort(key=lambda i: group(items[i]))
        kwargs = {**({"fresh": True} if fresh else {}), **({"retire": True} if retire else {})}
        if self.streamer is None:
            results = enumerate(self.mapper(fn, [items[i] for i in order], f"{self.stage}: {desc}", **kwargs))
        else:
            results = self.streamer(fn, [items[i] for i in order], f"{self.stage}: {desc}", **kwargs)
        return ((order[j], result) for j, result in results)

    def log(self, message: str) -> None:
        print(f"[{self.stage}] {message}", file=sys.stderr, flush=True)

    def count(self, name: str, value) -> None:
        try:    # counts go into the artifact's manifest.json (strict JSON: no NaN or infinity)
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise PipelineError(f"stage '{self.stage}': count '{name}': {value!r} is not a finite JSON value ({exc})") from None
        self.counts[name] = value

    def check(self, name: str, expected, found, tol: float = 0.0) -> None:
        """Record a consistency check; a failure aborts the stage before anything is published."""
        ok = _equal(expected, found, tol)
        self.checks.append({"name": name, "expected": expected, "found": found, "tol": tol, "ok": ok})
        if not ok:
            raise CheckFailed(f"stage '{self.stage}': check '{name}' failed: expected {expected!r}, found {found!r}"
                              + (f" (tolerance {tol})" if tol else ""))

    def require(self, name: str, condition: bool, detail: str) -> None:
        """A check stated as a condition (e.g. success rate >= 0.9)."""
        self.checks.append({"name": name, "expected": True, "found": bool(condition), "detail": detail,
                            "ok": bool(condition)})
        if not condition:
            raise CheckFailed(f"stage '{self.stage}': check '{name}' failed: {detail}")


def _equal(a, b, tol: float) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if isinstance(a, float) or isinstance(b, float):
            return math.isclose(a, b, rel_tol=0.0, abs_tol=tol) if tol else a == b
    return a == b
