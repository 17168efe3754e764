"""Generic command line: run, status, verify, show, gc, plus the application's own tools.

Every user error is one line on stderr and a non-zero exit; unexpected failures print one line
pointing at a log file with the full traceback.
"""
from __future__ import annotations

import argparse
import difflib
import math
import os
import re
import sys
import time
from pathlib import Path

from pipeline.app import App
from pipeline.errors import PipelineError

COMMANDS = ("run", "status", "verify", "show", "gc")


def build_parser(app: App) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=app.name, description="Content-hashed experiment pipeline.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("run", help="run stages and whatever upstream is missing or stale (STAGE or "
                                    "STAGE:VARIANT; none: every instance)")
    r.add_argument("stages", nargs="*", metavar="STAGE")
    r.add_argument("--manifest", "-m", default=app.default_manifest)
    r.add_argument("--force", nargs="+", default=[], metavar="STAGE", help="rerun these even if cached")
    r.add_argument("--only", action="store_true", help="refuse to run upstream stages")
    r.add_argument("--executor", default="local", help="local | ray")
    r.add_argument("--workers", type=int, default=None, help="worker processes (default: number of cores)")
    r.add_argument("--max-memory", default=None, metavar="SIZE",
                   help="keep this process and its local workers together under SIZE (e.g. 6G, 3500M) by running "
                        "fewer workers; a stage starts with as many as fit at its last run's worker peak")
    r.add_argument("--ray-address", default=None, help="existing Ray cluster (default: start a local one)")
    r.add_argument("--ray-code", choices=("ship", "installed"), default="ship",
                   help="on a cluster: send this project's code with the run (default), or use the copy installed "
                        "on the nodes (checked against this one's either way)")
    r.add_argument("--ray-store", choices=("auto", "shared", "transfer"), default="auto",
                   help="on a cluster: items read and write the artifact store by path where every node sees it "
                        "(shared), else their files travel through Ray's object store (auto, the default); "
                        "shared refuses a node that does not see it, transfer always ships")
    r.add_argument("--ray-retries", type=int, default=None, metavar="N",
                   help="re-run an item lost with its Ray worker or node up to N times (default: 3)")
    r.add_argument("--lock-wait", type=float, default=None, metavar="SECONDS",
                   help="wait at most this long for a stage another live run is building (default: until it is done)")
    r.add_argument("--no-wait", action="store_true", help="fail at once on a stage another live run is building")
    s = sub.add_parser("status", help="per stage instance: up-to-date / invalid (damaged file) / stale (why) / missing")
    s.add_argument("--manifest", "-m", default=app.default_manifest)
    sub.add_parser("verify", help="re-hash every artifact file; non-zero exit on any finding")
    sh = sub.add_parser("show", help="the current artifact's manifest, human-readable")
    sh.add_argument("stage")
    sh.add_argument("--manifest", "-m", default=app.default_manifest)
    g = sub.add_parser(
        "gc", help="delete artifacts that no manifest in scope uses (and empty .trash/)",
        description="Delete artifacts that no manifest in scope currently uses, and empty .trash/ (damaged "
                    "artifacts moved aside by `run`). Scope: every *.toml directly in the manifests directory "
                    "(except names the app excludes) plus each --manifest PATH. A stage whose current key cannot "
                    "be computed (an upstream artifact missing or damaged) keeps its last build for that manifest. "
                    "Refuses, deleting nothing, when any manifest in scope fails to load or resolve.")
    g.add_argument("--dry-run", action="store_true", help="list what would be deleted, delete nothing")
    g.add_argument("--manifest", "-m", action="append", default=[], metavar="PATH",
                   help="also keep what this manifest file uses (repeatable)")
    g.add_argument("--workspace", action="store_true",
                   help="keep what the manifests in scope use (the default; stated for explicitness)")
    g.add_argument("--keep-latest", "--all-manifests", dest="keep_latest", action="store_true",
                   help="also keep every artifact a latest-<manifest>.json pointer names (the last build "
                        "of every manifest ever run, including manifests no longer on disk)")
    for name, (help_text, _) in sorted(app.tools.items()):
        sub.add_parser(name, help=help_text, add_help=False)
    return p


def main(app: App, argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in app.tools:
        return _guard(lambda: app.tools[argv[0]][1](argv[1:]), app)
    parser = build_parser(app)
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        known = list(COMMANDS) + sorted(app.tools)
        hint = difflib.get_close_matches(argv[0], known, n=1)
        tip = f" (did you mean '{hint[0]}'?)" if hint else ""
        print(f"{app.name}: unknown command '{argv[0]}'{tip}; commands: {', '.join(known)}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    return _guard(lambda: _dispatch(app, args), app)


def _dispatch(app: App, args) -> int:
    from pipeline.engine import Engine
    from pipeline.executors import Executor
    from pipeline.explain import status_rows
    from pipeline.maintenance import describe_record, gc, verify_store
    from pipeline.store import Store

    if args.command == "verify":
        findings = verify_store(Store(app.store_dir, app.cache), app.file_checks)
        for f in findings:
            print(f, file=sys.stderr)
        n = len(Store(app.store_dir).all_artifacts())
        print(f"verify: {n} artifacts, {len(findings)} findings", file=sys.stderr)
        return 1 if findings else 0
    if args.command == "gc":
        doomed, notes = gc(app, args.dry_run, manifests=args.manifest, keep_latest=args.keep_latest)
        for n in notes:
            print(f"gc: {n}", file=sys.stderr)
        for p in doomed:
            print(f"{'would delete' if args.dry_run else 'deleted'} {p}")
        return 0
    manifest = app.load_manifest(args.manifest)
    if args.command == "status":
        rows = status_rows(Engine(app, manifest))
        width = max(len(r[0]) for r in rows)
        for name, state, why in rows:
            print(f"{name:<{width}}  {state:<10}  {'; '.join(why)}")
        return 0
    if args.command == "show":
        engine = Engine(app, manifest)
        stage = engine.instance(args.stage).stage
        res = engine.resolve(args.stage)
        if res.record is not None:
            print(describe_record(res.record.meta))
            return 0
        if res.invalid:
            try:
                meta = engine.store.read_record(engine.store.dir_for(stage, res.key)).meta
            except PipelineError:
                raise PipelineError(f"{res.problem}; `{app.name} run {args.stage}` rebuilds it") from None
            print(f"(invalid: {engine.store.rel_text(res.problem)}; `{app.name} run {args.stage}` rebuilds it)")
            print(describe_record(meta))
            return 1
        latest = engine.store.latest(stage, engine.latest_name(args.stage))
        if latest is None:
            raise PipelineError(f"{app.store_dir}/{stage}: no artifact for stage '{args.stage}' under manifest "
                                f"'{manifest.name}'; run `{app.name} run {args.stage}`")
        print(f"(stale: the current key differs; this is the last artifact built for '{manifest.name}')")
        print(describe_record(latest.meta))
        return 0
    if args.command == "run":
        if args.ray_retries is not None and args.ray_retries < 0:
            raise PipelineError(f"--ray-retries: expected an integer >= 0, got {args.ray_retries}")
        executor = Executor(args.executor, args.workers, args.ray_address, ray_ship_code=args.ray_code == "ship",
                            ray_retries=args.ray_retries, ray_store=args.ray_store,
                            max_memory_mb=parse_size_mb(args.max_memory) if args.max_memory is not None else None)
        try:
            wait = args.lock_wait
            if wait is not None and (not math.isfinite(wait) or wait < 0):   # nan or inf: wait forever or never
                raise PipelineError(f"--lock-wait: expected a finite number of seconds >= 0, got {wait}")
            if args.no_wait:
                if wait is not None:
                    raise PipelineError("--no-wait and --lock-wait: expected one of them, got both")
                wait = 0.0
            engine = Engine(app, manifest, executor, lock_wait=wait)
            t0 = time.time()
            done = engine.run(args.stages or None, force=tuple(args.force), only=args.only)
        finally:
            executor.close()
        ran = sum(1 for _, a in done if a == "ran")
        print(f"run: {ran} ran, {len(done) - ran} cached ({time.time() - t0:.1f} s)", file=sys.stderr)
        return 0
    raise AssertionError(args.command)


def parse_size_mb(text: str) -> float:
    """'6G', '6GB', '3500M', '3500MB' (binary units, any case) -> MB."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([MG])(?:I?B)?\s*", text, re.IGNORECASE)
    if m is None:
        raise PipelineError(f"--max-memory: expected a size such as 6G or 3500M, got {text!r}")
    value = float(m.group(1)) * (1024 if m.group(2).upper() == "G" else 1)
    if value <= 0:
        raise PipelineError(f"--max-memory: expected a size above 0, got {text!r}")
    return value


def _guard(fn, app: App) -> int:
    try:
        return int(fn() or 0)
    except PipelineError as exc:
        print(f"{app.name}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except (ValueError, FileNotFoundError) as exc:  # library input errors are one-line by contract
        print(f"{app.name}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and closed: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print(f"{app.name}: interrupted; nothing partial was published", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: keep the traceback, but in a file
        from pipeline.engine import format_traceback

        logs = Path(app.store_dir) / ".logs"
        logs.mkdir(parents=True, exist_ok=True)
        log = logs / f"crash-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        log.write_text(format_traceback(exc))
        print(f"{app.name}: internal error: {type(exc).__name__}: {exc} (traceback in {log})", file=sys.stderr)
        return 1
