"""`figures` stage: the paper's kinds of figures from the evaluation and cost tables (no matplotlib), drawn in
a worker (ulap/jobs/figures.py) and written here."""
from __future__ import annotations

import json
import math

from ulap.analysis.summary import PRIOR_METHODS
from ulap.io.tables import COMPARISON_COSTS, COSTS, LATENCY, LONGER_CHUNK, REPLAY, SUMMARY
from ulap.jobs.figures import figure, figures_job


def planned(ctx) -> list[dict]:
    """The figures the evaluation, cost and replay tables call for."""
    ev, costs = ctx.input("evaluate"), ctx.input("costs")
    summary = SUMMARY.read(ev.file("summary.csv"))
    out = []
    if any(not r["family"].startswith("latency") for r in summary):   # no grid: manifests/latency.toml
        out.append(figure("frontier", "frontier", summary, name="frontier"))
    suites = SUMMARY.read(ev.file("summary_suites.csv"))
    if len({r["task"] for r in suites}) > 1:   # per-suite panels (paper: one panel per LIBERO suite)
        out.append(figure("frontier_suites", "frontier", [r for r in summary if r["task"] == "ALL"] + suites,
                          name="frontier_suites", title="Success rate vs VLA-call reduction"))
    overall = [r for r in summary if r["task"] == "ALL"]
    if any(r["family"] in PRIOR_METHODS for r in overall):  # paper §4.2, the prior-methods comparison figure
        out.append(figure("baselines", "baselines", overall))
    latency = LATENCY.read(ev.file("latency.csv"))
    if latency:
        out.append(figure("latency", "latency", latency))
    longer = LONGER_CHUNK.read(ev.file("longer_chunk.csv"))
    if longer:
        out.append(figure("longer_chunk", "longer_chunk", longer, ulap_rows=summary))
    priced = [r for r in COSTS.read(costs.file("costs.csv")) if r["time_per_success_s"] is not None]  # no successes: no cost
    if priced:
        out.append(figure("costs", "costs", priced))
    compared = [r for r in COMPARISON_COSTS.read(costs.file("comparison_costs.csv"))
                if r["time_per_success_s"] is not None]   # paper the prior-methods comparison figure: each local path at its own profile
    if any(r["family"] in PRIOR_METHODS for r in compared):
        out.append(figure("baselines_costs", "costs", compared, name="baselines_costs", table="comparison_costs"))
    replay = [r for r in REPLAY.read(ctx.input("replay").file("replay.csv"))
              if r["rmse_reduction_pct"] is not None and not math.isnan(r["rmse_reduction_pct"])]
    if replay:
        out.append(figure("replay", "replay", replay))
    return out


def run(ctx):
    folder = ctx.output_dir("figures")
    (made,) = ctx.map(figures_job, [planned(ctx)], desc="figures", retire=True)   # vl-convert stays in no process
    index = {}
    for name, files in made.items():
        for file, data in files.items():
            (folder / file).write_bytes(data)
        index[name] = sorted((folder / file).relative_to(ctx.out).as_posix() for file in files)
    ctx.output("figures.json").write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    ctx.count("figures", len(index))
    for name, files in index.items():
        ctx.require(f"{name} has png+svg+spec", {f.rsplit(".", 1)[-1] for f in files} >= {"png", "svg", "json"},
                    f"{name}: files {files}")
