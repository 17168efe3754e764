"""Plan and run the DAG for one manifest; compute each stage's key.

A stage's key is `key_of(parts)` over:

* stage, entry (module:function), engine_format
* params:   {declared dotted key: canonical value}
* inputs:   {dep: {file: sha256}} of the intact upstream artifacts (volatile files excluded)
* input_counts: {dep: counts} the upstream recorded with ctx.count (stages read them)
* code:     {file: normalized-AST sha256} over the stage module's project import closure
* versions: {distribution: version} behind the closure's third-party imports, plus App.versions_of
* python:   major.minor.micro
* env:      {name: value or None} for App.env_keys + Stage.env_keys
* data:     {label: content hash} of DataPath fields inside the params and of Stage.data_paths
* manifest_name: only for stages declared with reads_manifest_name
* variants: {variant: {dotted key: canonical value}} of the overrides, only for gathering stages
  (Stage.deps_all_variants)

Variants: the engine runs instances (pipeline/app.py `App.instances`). An instance's key parts are
the ones above with its variant's parameters and its inputs labelled by stage name, never by
instance name, so an instance equal to the base in everything gets the base's key and shares its
artifact in artifacts/<stage>/<key16>/. Manifests without variants get exactly the keys they had.

Nothing about the host, the time or the store's location enters a key.
"""
from __future__ import annotations

import difflib
import json
import os
import shutil
import socket
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from pipeline import memory
from pipeline.app import ENGINE_FORMAT, App, Instance
from pipeline.environment import env_values, python_version
from pipeline.errors import PipelineError, StaleInput
from pipeline.executors import Executor
from pipeline.hashing import canonical_json, key_of, sha256_text
from pipeline.locks import StageLock
from pipeline.manifest import Manifest
from pipeline.params import (
    canonical_values,
    data_path_values,
    field_annotation,
    params_view,
)
from pipeline.stage import Context, InputArtifact, ManifestGuard, check_outputs
from pipeline.store import Record, Store


@dataclass
class Resolved:
    key: str | None          # None when an upstream artifact is missing or invalid
    record: Record | None    # the intact artifact for `key`, if any
    parts: dict | None
    blocked_by: str | None = None
    problem: str | None = None   # this stage's artifact for `key` exists but is invalid (names the file)
    blocked_why: str = ""

    @property
    def invalid(self) -> bool:
        return self.problem is not None


class Engine:
    def __init__(self, app: App, manifest: Manifest, executor: Executor | None = None, lock_wait: float | None = None):
        self.app = app
        self.manifest = manifest
        self.store = Store(app.store_dir, app.cache)
        self.executor = executor or Executor("local", 1)
        if not self.executor.release:
            self.executor.release = app.worker_release
        if getattr(self.executor, "kind", None) == "ray" and self.executor.deployment is None:
            from pipeline.ray_cluster import Deployment

            self.executor.deployment = Deployment(
                code_root=app.root, packages=("pipeline", *app.packages), store_dir=app.store_dir,
                versions=lambda: {d: v for s in app.stages for d, v in app.versions(s.name).items()},
                ship_code=self.executor.ray_ship_code, store_mode=self.executor.ray_store)
        self.lock_wait = lock_wait
        self._resolved: dict[str, Resolved] = {}
        self._data_paths: dict[str, dict[str, str]] = {}
        self.instances: dict[str, Instance] = {i.name: i for i in app.instances(
            {v: var.group for v, var in manifest.variants.items()})}
        self.order: list[str] = list(self.instances)

    # ---- instances -------------------------------------------------------------------------
    def instance(self, name: str) -> Instance:
        """The instance `stage` or `stage:variant`; one-line error with the closest name otherwise."""
        if name in self.instances:
            return self.instances[name]
        stage, sep, variant = name.partition(":")
        self.app.stage(stage)    # unknown stage: the app's own message
        mname = self.manifest.name
        if self.app.stage(stage).gathers:
            raise PipelineError(f"stage '{stage}' gathers every variant (deps_all_variants), so it has one "
                                f"instance, '{stage}', not '{name}'")
        tables = " or ".join(f"[{g}.*]" for g in self.app.instance_groups)
        if not self.manifest.variants:
            raise PipelineError(f"unknown stage instance '{name}': manifest '{mname}' declares no {tables}")
        hint = difflib.get_close_matches(name, self.order, n=1)
        tip = f" (did you mean '{hint[0]}'?)" if hint else ""
        raise PipelineError(f"unknown stage instance '{name}'{tip}; instances of manifest '{mname}' "
                            f"({tables}): {', '.join(self.manifest.variants)}")

    def latest_name(self, name: str) -> str:
        """The name of an instance's latest-<...>.json pointer: the manifest's, or <manifest>@<variant>."""
        v = self.instance(name).variant
        return f"{self.manifest.name}@{v}" if v else self.manifest.name

    def reports_dir(self, name: str) -> Path:
        """reports/<manifest>/ for the base manifest, reports/<manifest>/<group>/<variant>/ otherwise."""
        v = self.instance(name).variant
        base = self.app.reports_dir / self.manifest.name
        return base / self.manifest.variants[v].group / v if v else base

    def _downstream(self, names: set[str]) -> set[str]:
        out = set(names)
        for n in self.order:
            if any(d in out for d in self.instances[n].deps):
                out.add(n)
        return out

    def upstream(self, names: list[str]) -> list[str]:
        """`names` and every instance they depend on, in run order."""
        need: set[str] = set()
        todo = list(names)
        while todo:
            n = todo.pop()
            if n not in need:
                need.add(n)
                todo.extend(self.instance(n).deps)
        return [n for n in self.order if n in need]

    # ---- keys ------------------------------------------------------------------------------
    def params(self, name: str) -> dict:
        """{declared dotted key: canonical value}: what enters the key and what the stage may read."""
        inst = self.instance(name)
        stage = self.app.stage(inst.stage)
        where = str(self.manifest.path) + (f": variant '{inst.variant}'" if inst.variant else "")
        return canonical_values(self.manifest.data_for(inst.variant), stage.keys, self.app.canonicalize, where, name)

    def variant_overrides(self, stage=None) -> dict[str, dict]:
        """{variant: {dotted key: canonical value}}: what a gathering stage may read about the variants
        it gathers (every variant when `stage` is None)."""
        hook = self.app.canonicalize
        return {v: {k: json.loads(canonical_json(hook(k, x) if hook else x)) for k, x in var.overrides.items()}
                for v, var in self.manifest.variants.items() if stage is None or stage.gathers_group(var.group)}

    def data_hashes(self, name: str, params: dict) -> dict[str, str]:
        """{label: content hash}: DataPath fields in the declared params, then Stage.data_paths."""
        stage = self.app.stage(self.instance(name).stage)
        out: dict[str, str] = {}
        shown: dict[str, str] = {}
        for k, value in params.items():
            for label, raw in data_path_values(field_annotation(self.app.schema, k), value, k):
                path = self._path(raw)
                if not path.exists():
                    raise PipelineError(f"{self.manifest.path}: {label}: data path '{raw}' does not exist "
                                        f"(stage '{name}' hashes its content)")
                out[label] = self._content_hash(path)
                shown[label] = str(path)
        view = params_view(params, name)
        for hook in stage.data_hooks():
            for raw in hook(view) or ():
                path = self._path(raw)
                if not path.exists():
                    raise PipelineError(f"{self.manifest.path}: stage '{name}' needs data path '{raw}' "
                                        f"(from Stage.data_paths), which does not exist")
                label = self._portable(path)
                out[label] = self._content_hash(path)
                shown[label] = str(path)
        self._data_paths[name] = shown
        return out

    def _path(self, raw) -> Path:
        return self.app.data_path(raw)

    def _portable(self, path: Path) -> str:
        return self.app.portable_label(path)

    def _content_hash(self, path: Path) -> str:
        cache = self.app.cache
        if path.is_file():
            return cache.sha256(path)
        files = []
        seen = set()
        for dirpath, dirnames, filenames in os.walk(path, followlinks=True):
            real = os.path.realpath(dirpath)
            if real in seen:
                dirnames[:] = []
                continue
            seen.add(real)
            dirnames.sort()
            for fn in sorted(filenames):
                p = Path(dirpath) / fn
                if p.is_file():
                    files.append([p.relative_to(path).as_posix(), cache.sha256(p)])
        return "dir:" + sha256_text(canonical_json(sorted(files)))

    def key_parts(self, name: str, inputs: dict[str, Record]) -> dict:
        """Key parts of an instance; `inputs` maps each input label (Instance.inputs) to its record."""
        inst = self.instance(name)
        stage = self.app.stage(inst.stage)
        params = self.params(name)
        labels = [label for label, _ in inst.inputs]
        parts = {
            "stage": stage.name,
            "entry": stage.entry,
            "engine_format": ENGINE_FORMAT,
            "params": params,
            "inputs": {d: inputs[d].files for d in labels},
            "input_counts": {d: inputs[d].meta.get("counts", {}) for d in labels},  # readable via ctx.input(d).counts
            "code": self.app.code.code_hash(stage.module, stage.name),
            "versions": self.app.versions(stage.name),
            "python": python_version(),
            "env": env_values(self.app.env_keys + stage.env_keys),
            "data": self.data_hashes(name, params),
        }
        if stage.reads_manifest_name:
            parts["manifest_name"] = self.manifest.name
        if stage.gathers:
            parts["variants"] = self.variant_overrides(stage)
        return parts

    def resolve(self, name: str) -> Resolved:
        if name in self._resolved:
            return self._resolved[name]
        inst = self.instance(name)
        inputs = {}
        for d in inst.after:     # order-only: resolved (so status can name it), never part of the key
            self.resolve(d)
        for label, d in inst.inputs:
            r = self.resolve(d)
            if r.record is None:
                why = f"upstream '{d}' is invalid" if r.invalid else f"upstream '{d}' has no current artifact"
                res = Resolved(None, None, None, blocked_by=d, blocked_why=why)
                self._resolved[name] = res
                return res
            inputs[label] = r.record
        parts = self.key_parts(name, inputs)
        key = key_of(parts)
        record, problem = self.store.lookup(inst.stage, key)
        res = Resolved(key, record, parts, problem=problem)
        self._resolved[name] = res
        return res

    def _invalidate(self, name: str) -> None:
        """Forget what depends on `name`, and on every instance of its stage (they may share its artifact)."""
        stage = self.instance(name).stage
        for n in self._downstream({i for i, inst in self.instances.items() if inst.stage == stage}):
            self._resolved.pop(n, None)

    # ---- run -------------------------------------------------------------------------------
    def run(self, targets: list[str] | None = None, force: tuple[str, ...] = (), only: bool = False) -> list[tuple[str, str]]:
        targets = targets or list(self.order)
        for n in list(targets) + list(force):
            self.instance(n)
        plan = [n for n in self.order if n in set(targets)] if only else self.upstream(targets)
        self.store.clean_tmp()
        done = []
        try:
            for name in plan:
                res = self.resolve(name)
                if res.key is None:
                    up = self._resolved[res.blocked_by]
                    detail = f" ({self.store.rel_text(up.problem)})" if up.invalid else ""
                    raise StaleInput(f"stage '{name}': {res.blocked_why}{detail}; run without --only to build it")
                note = ""
                if res.record is not None and name not in force:
                    action, record = "cached", res.record
                else:
                    if res.invalid:
                        print(f"[{name}] invalid artifact: {self.store.rel_text(res.problem)}; rebuilding",
                              file=sys.stderr, flush=True)
                    record, action, note = self._execute(name, res, forced=name in force)
                    self._invalidate(name)
                    self._resolved[name] = Resolved(res.key, record, res.parts)
                stage = self.app.stage(self.instance(name).stage)
                self.store.set_latest(stage.name, self.latest_name(name), record.key)
                if stage.export is not None:
                    stage.export(record.path, self.reports_dir(name))
                print(f"[{name}] {action}{note} {record.key[:16]}", file=sys.stderr, flush=True)
                done.append((name, action))
                self.app.cache.save()
        finally:
            self.app.cache.save()
        return done

    def _execute(self, name: str, res: Resolved, forced: bool) -> tuple[Record, str, str]:
        """Build the artifact under its lock. Returns (record, action, note): action 'cached' when
        another process published it while this one waited for the lock."""
        inst = self.instance(name)
        stage = self.app.stage(inst.stage)
        with StageLock(self.store.locks, stage.name, res.key, self.lock_wait):
            if not forced:
                again, _ = self.store.lookup(stage.name, res.key)  # published by another process meanwhile?
                if again is not None:
                    return again, "cached", f" (built by PID {again.meta.get('pid', '?')})"
            inputs = {label: self._input(name, d) for label, d in inst.inputs}
            tmp = self.store.new_tmp(stage.name, res.key)
            params = params_view(res.parts["params"], name)
            ctx = Context(stage=name, out=tmp, params=params,
                          manifest=ManifestGuard(self.manifest, name, stage.reads_manifest_name),
                          inputs=inputs, mapper=self.executor.map, streamer=self.executor.imap_unordered, key=res.key, root=self.app.project,
                          resolve=self.app.data_path,
                          variant=inst.variant, variant_overrides=res.parts.get("variants", {}),
                          gathered=stage.deps_all_variants, declared=(*stage.outputs, *stage.optional_outputs))
            t0 = time.time()
            self.executor.begin(f"{name}@{res.key}", self._expected_worker_mb(name))
            try:
                stage.function()(ctx)
                check_outputs(name, [p.relative_to(tmp).as_posix() for p in tmp.rglob("*") if p.is_file()],
                              stage.outputs, stage.optional_outputs)
                for rel in sorted(ctx.volatile):
                    if not (tmp / rel).is_file():
                        raise PipelineError(f"stage '{name}' marked '{rel}' volatile but did not write it")
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            meta = {
                "stage": stage.name, "key": res.key, "engine_format": ENGINE_FORMAT, "parts": res.parts,
                "manifest": self.manifest.name, "manifest_path": str(self.manifest.path),
                **({"variant": inst.variant} if inst.variant else {}),   # provenance: the instance that built it
                "input_keys": {label: inputs[label].key for label, _ in inst.inputs},
                "data_paths": self._data_paths.get(name, {}),
                "counts": ctx.counts, "checks": ctx.checks, "volatile": sorted(ctx.volatile),
                # provenance for people; never part of a key
                "wall_s": round(time.time() - t0, 3), "host": socket.gethostname(), "pid": os.getpid(),
                "peak_rss_mb": self._peaks(),
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            }
            try:
                record, moved = self.store.publish(tmp, stage.name, res.key, meta)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
            if moved is not None:
                print(f"[{name}] the invalid artifact was moved to {self.store.rel(moved)}", file=sys.stderr, flush=True)
            return record, "ran", ""

    def _expected_worker_mb(self, name: str) -> float | None:
        """The largest worker peak (MB) of the instance's last build, from its latest artifact: what a
        memory-bounded executor sizes its pool by. None when it never ran or recorded no worker, and
        without a memory limit (nothing is read then)."""
        if getattr(self.executor, "max_memory_mb", None) is None:
            return None
        latest = self.store.latest(self.instance(name).stage, self.latest_name(name))
        workers = ((latest.meta.get("peak_rss_mb") or {}).get("workers") or []) if latest is not None else []
        try:
            return max(float(w) for w in workers) if workers else None
        except (TypeError, ValueError):
            return None

    def _peaks(self) -> dict:
        """Peak resident memory (MB) while the stage ran: this process, and each worker that ran its items."""
        workers = {pid: mb for pid, mb in self.executor.peaks_mb().items() if pid != os.getpid()}
        return {"main": round(memory.peak_rss_mb(), 1), "workers": sorted(workers.values(), reverse=True)}

    def _input(self, name: str, dep: str) -> InputArtifact:
        """An upstream artifact, re-checked right before the stage reads it."""
        r = self.resolve(dep).record
        dep_stage = self.instance(dep).stage
        again, problem = self.store.lookup(dep_stage, r.key)
        if again is None:
            raise PipelineError(f"stage '{name}': input '{dep}' is no longer intact "
                                f"({problem or 'artifact removed from the store'}); run again to rebuild it")
        return InputArtifact(stage=dep_stage, key=again.key, path=again.path, files=again.files,
                             counts=again.meta.get("counts", {}), volatile=frozenset(again.meta.get("volatile", ())))


def format_traceback(exc: BaseException) -> str:
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
