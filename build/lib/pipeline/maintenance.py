"""Store-wide operations: verify every byte, garbage-collect unreachable artifacts, show one."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from pipeline.app import App
from pipeline.errors import PipelineError
from pipeline.hashing import key_of
from pipeline.locks import StageLock
from pipeline.store import MANIFEST, Store, full_problems


def verify_store(store: Store, file_checks: dict | None = None) -> list[str]:
    """Re-hash every artifact file; one finding per missing, extra or changed file.

    `file_checks` maps a file suffix to a callable(path) raising ValueError for unreadable content
    (e.g. a truncated MCAP), reported as a finding too. Fresh hashes refresh the stat cache.
    """
    findings = []
    for path in store.all_artifacts():
        try:
            rec = store.read_record(path)
        except PipelineError as exc:
            findings.append(str(exc))
            continue
        if path.name != rec.key[:16] or path.parent.name != rec.meta.get("stage"):
            findings.append(f"{path}: manifest describes {rec.meta.get('stage')}/{rec.key[:16]}, not this directory")
        parts = rec.meta.get("parts")
        if isinstance(parts, dict) and key_of(parts) != rec.key:
            findings.append(f"{path / MANIFEST}: recorded key does not match its recorded key parts")
        problems = full_problems(rec)
        findings += problems
        if not problems:
            for rel, o in rec.meta["outputs"].items():
                store.cache.remember(path / rel, o["sha256"])
        for rel in rec.meta["outputs"]:
            for suffix, check in (file_checks or {}).items():
                if rel.endswith(suffix) and (path / rel).is_file():
                    try:
                        check(path / rel)
                    except ValueError as exc:
                        findings.append(f"{path / rel}: unreadable: {exc}")
    store.cache.save()
    return findings


def reachable(app: App, manifests: list[Path]) -> tuple[set[Path], list[str], list[str]]:
    """Artifact dirs the given manifests currently use: (keep, notes, failures).

    A stage whose key cannot be computed because an upstream artifact is missing or invalid keeps
    the artifact its latest-<manifest>.json pointer names (rebuilding the upstream usually brings
    that key back). An invalid current artifact is kept too: `run` moves it to .trash/ itself.
    A manifest that does not load, or whose keys cannot be computed, is a failure."""
    from pipeline.engine import Engine

    keep, notes, failures = set(), [], []
    for mpath in manifests:
        try:
            manifest = app.load_manifest(str(mpath))
            engine = Engine(app, manifest)
            for name in engine.order:          # every instance: the base manifest's and each variant's
                stage = engine.instance(name).stage
                res = engine.resolve(name)
                if res.record is not None:
                    keep.add(res.record.path)
                elif res.key is not None and res.invalid:
                    keep.add(engine.store.dir_for(stage, res.key))
                elif res.key is None:
                    latest = engine.store.latest_key(stage, engine.latest_name(name))
                    if latest and engine.store.dir_for(stage, latest).is_dir():
                        keep.add(engine.store.dir_for(stage, latest))
                        notes.append(f"kept {stage}/{latest[:16]} (last built for '{engine.latest_name(name)}'; "
                                     f"current key unknown: {res.blocked_why})")
        except PipelineError as exc:
            failures.append(f"{mpath}: {exc}" if str(mpath) not in str(exc) else str(exc))
    return keep, notes, failures


def gc(app: App, dry_run: bool, manifests: list[str] = (), keep_latest: bool = False) -> tuple[list[Path], list[str]]:
    """Delete artifacts that no manifest in scope uses, and empty .trash/.

    Scope: every manifest in manifests_dir (minus App.manifest_exclude) plus each of `manifests`;
    `keep_latest` also keeps every artifact a latest-<manifest>.json pointer names. Deletes nothing
    and raises when any manifest in scope fails to load or resolve."""
    store = Store(app.store_dir, app.cache)
    scope = list(app.manifest_paths())
    for m in manifests:
        p = Path(m)
        if not p.is_file():
            raise PipelineError(f"{p}: manifest file not found (gc --manifest)")
        if p.resolve() not in {q.resolve() for q in scope}:
            scope.append(p)
    keep, notes, failures = reachable(app, scope)
    if failures:
        more = f" (and {len(failures) - 1} more)" if len(failures) > 1 else ""
        raise PipelineError(f"gc: refusing to delete anything: {failures[0]}{more}")
    if keep_latest:
        for stage, _, key in store.latest_pointers():
            keep.add(store.dir_for(stage, key))
    doomed = [p for p in store.all_artifacts() if p not in keep]
    if store.trash.is_dir():
        doomed += sorted(store.trash.iterdir())
    if not dry_run:
        for p in doomed:
            shutil.rmtree(p)
        store.clean_tmp()
        _drop_unheld_locks(store)
        app.cache.save()
        current = app.distributions.fingerprint()
        app.cache.prune(lambda ns, name: name == current if ns == "dists" else os.path.exists(name))
    return doomed, notes


def _drop_unheld_locks(store: Store) -> None:
    if not store.locks.is_dir():
        return
    for p in store.locks.glob("*.lock"):
        stage, _, key = p.name[: -len(".lock")].rpartition(".")
        lock = StageLock(store.locks, stage, key) if stage else StageLock(store.locks, key)
        if lock.path == p and lock.try_acquire():
            lock.release()   # unlinks it while holding it


def describe_record(meta: dict) -> str:
    parts = meta.get("parts") or {}
    lines = [f"stage     {meta['stage']}", f"key       {meta['key']}", f"manifest  {meta.get('manifest')}",
             f"created   {meta.get('created')} on {meta.get('host')} by PID {meta.get('pid')} ({meta.get('wall_s')} s)",
             "params    " + json.dumps(parts.get("params", meta.get("params", {})), sort_keys=True)]
    for dep, key in sorted(meta.get("input_keys", {}).items()):
        lines.append(f"input     {dep} {key[:16]} ({len(parts.get('inputs', {}).get(dep, {}))} files)")
    code = parts.get("code", {})
    lines.append(f"code      {len(code)} files: " + ", ".join(sorted(code)))
    lines.append("versions  " + (", ".join(f"{k} {v}" for k, v in sorted(parts.get("versions", {}).items())) or "-"))
    lines.append(f"python    {parts.get('python')}")
    if parts.get("env"):
        lines.append("env       " + ", ".join(f"{k}={'<unset>' if v is None else repr(v)}"
                                              for k, v in sorted(parts["env"].items())))
    shown = meta.get("data_paths", {})
    for label, digest in sorted(parts.get("data", {}).items()):
        lines.append(f"data      {label} {digest[:20]}" + (f" ({shown[label]})" if label in shown else ""))
    for k, v in sorted(meta.get("counts", {}).items()):
        lines.append(f"count     {k} = {v}")
    for c in meta.get("checks", []):
        lines.append(f"check     {'ok  ' if c.get('ok') else 'FAIL'} {c['name']}: expected {c.get('expected')!r}, found {c.get('found')!r}")
    outs = meta.get("outputs", {})
    total = sum(o["size"] for o in outs.values())
    vol = set(meta.get("volatile", ()))
    lines.append(f"outputs   {len(outs)} files, {total} bytes")
    for rel, o in sorted(outs.items())[:20]:
        lines.append(f"          {rel}  {o['size']} B  {o['sha256'][:16]}" + ("  (volatile)" if rel in vol else ""))
    if len(outs) > 20:
        lines.append(f"          ... and {len(outs) - 20} more")
    return "\n".join(lines)


__all__ = ["MANIFEST", "describe_record", "gc", "reachable", "verify_store"]
