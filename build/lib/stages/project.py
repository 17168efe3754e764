"""`ulap init [DIR]`: make a project folder for an installed pipeline.

A project holds what a user owns: `manifests/` (copies of the packaged experiment manifests, theirs to
edit), the artifact store `artifacts/`, `reports/`, and the marker file `ulap-project.toml` by which
`ulap` finds the project from any folder inside it (stages/app.py project_root). The code stays where
it was installed.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from stages.app import PROJECT_MARKER, packaged_manifests

MARKER_TEXT = """# A vla-ulap project: `ulap` run in this folder (or below it) keeps its manifests, artifact store
# (artifacts/) and reports (reports/) here. Written by `ulap init`.
[project]
format = 1
"""


def init_project(target: Path, force: bool = False) -> list[str]:
    """Create the project folder; returns the manifests copied. Refuses (ValueError, one line) to
    overwrite a manifest that differs from the packaged one unless `force`."""
    target = Path(target)
    if target.exists() and not target.is_dir():
        raise ValueError(f"{target}: exists and is not a folder")
    source = sorted(packaged_manifests().glob("*.toml"))
    if not source:
        raise ValueError(f"{packaged_manifests()}: no packaged manifests found (a broken installation?)")
    mine = target / "manifests"
    clash = [p.name for p in source if (mine / p.name).is_file() and (mine / p.name).read_bytes() != p.read_bytes()]
    if clash and not force:
        raise ValueError(f"{mine}: {', '.join(clash)} differ from the packaged manifests; "
                         f"keep your edits, or pass --force to overwrite them")
    mine.mkdir(parents=True, exist_ok=True)
    for p in source:
        shutil.copyfile(p, mine / p.name)
    for sub in ("artifacts", "reports"):
        (target / sub).mkdir(exist_ok=True)
    marker = target / PROJECT_MARKER
    if not marker.is_file():
        marker.write_text(MARKER_TEXT)
    return [p.name for p in source]


def cli_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="ulap init", description="Make a project folder: manifests/ (copies of the "
                                 "packaged manifests), artifacts/, reports/ and ulap-project.toml.")
    ap.add_argument("directory", nargs="?", default=".", help="the project folder (default: the working directory)")
    ap.add_argument("--force", action="store_true", help="overwrite manifests that differ from the packaged ones")
    args = ap.parse_args(argv)
    target = Path(args.directory).resolve()
    try:
        names = init_project(target, force=args.force)
    except ValueError as exc:
        print(f"ulap init: error: {exc}", file=sys.stderr)
        return 2
    print(f"ulap init: project at {target} ({len(names)} manifests in manifests/); "
          f"next: cd {target} && ulap run --manifest smoke", file=sys.stderr)
    return 0
