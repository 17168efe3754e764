"""The `figures` stage's rendering as a worker job: vl-convert's engine (a JavaScript runtime and its font
database, 100-300 MB that stay once loaded) lives in a worker, not in the long-lived main process.

A figure is plain values: {"name", "builder" (a key of BUILDERS), "rows", "options" (the builder's keyword
arguments)}; the job returns each figure's files as bytes, named relative to the folder they were drawn in.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from ulap.report.figures import (
    build_baselines,
    build_costs,
    build_frontier,
    build_latency,
    build_longer_chunk,
    build_replay,
)

BUILDERS = {"frontier": build_frontier, "baselines": build_baselines, "latency": build_latency,
            "longer_chunk": build_longer_chunk, "costs": build_costs, "replay": build_replay}


def figure(key: str, builder: str, rows: list, **options) -> dict:
    """One figure of a figures_job item: `key` names it in the stage's index, `options` go to the builder."""
    if builder not in BUILDERS:
        raise ValueError(f"figure {key!r}: unknown builder {builder!r}; expected one of {sorted(BUILDERS)}")
    return {"name": key, "builder": builder, "rows": rows, "options": options}


def figures_job(figures: list[dict]) -> dict[str, dict[str, bytes]]:
    """Render every figure into one temporary folder; returns {figure name: {file name: bytes}}."""
    with tempfile.TemporaryDirectory(prefix="ulap-figures-") as tmp:
        made = {}
        for fig in figures:
            paths = BUILDERS[fig["builder"]](fig["rows"], tmp, **fig["options"])
            made[fig["name"]] = {Path(p).relative_to(tmp).as_posix(): Path(p).read_bytes() for p in paths}
    return made
