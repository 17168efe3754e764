"""`figures` stage: the paper's kinds of figures from the evaluation and cost tables (no matplotlib)."""
from __future__ import annotations

import json
import math

from ulap.analysis.summary import PRIOR_METHODS
from ulap.io.tables import COMPARISON_COSTS, COSTS, LATENCY, LONGER_CHUNK, REPLAY, SUMMARY
from ulap.report.figures import (
    build_baselines,
    build_costs,
    build_frontier,
    build_latency,
    build_longer_chunk,
    build_replay,
)


def run(ctx):
    ev, costs = ctx.input("evaluate"), ctx.input("costs")
    summary = SUMMARY.read(ev.file("summary.csv"))
    out = ctx.output_dir("figures")
    made = {}
    if any(not r["family"].startswith("latency") for r in summary):   # no grid: manifests/latency.toml
        made["frontier"] = build_frontier(summary, out, name="frontier")
    suites = SUMMARY.read(ev.file("summary_suites.csv"))
    if len({r["task"] for r in suites}) > 1:   # per-suite panels (paper: one panel per LIBERO suite)
        made["frontier_suites"] = build_frontier([r for r in summary if r["task"] == "ALL"] + suites, out,
                                                 name="frontier_suites", title="Success rate vs VLA-call reduction")
    overall = [r for r in summary if r["task"] == "ALL"]
    if any(r["family"] in PRIOR_METHODS for r in overall):  # paper §4.2, the prior-methods comparison figure
        made["baselines"] = build_baselines(overall, out)
    latency = LATENCY.read(ev.file("latency.csv"))
    if latency:
        made["latency"] = build_latency(latency, out)
    longer = LONGER_CHUNK.read(ev.file("longer_chunk.csv"))
    if longer:
        made["longer_chunk"] = build_longer_chunk(longer, out, ulap_rows=summary)
    priced = [r for r in COSTS.read(costs.file("costs.csv")) if r["time_per_success_s"] is not None]  # no successes: no cost
    if priced:
        made["costs"] = build_costs(priced, out)
    compared = [r for r in COMPARISON_COSTS.read(costs.file("comparison_costs.csv"))
                if r["time_per_success_s"] is not None]   # paper the prior-methods comparison figure: each local path at its own profile
    if any(r["family"] in PRIOR_METHODS for r in compared):
        made["baselines_costs"] = build_costs(compared, out, name="baselines_costs", table="comparison_costs")
    replay = [r for r in REPLAY.read(ctx.input("replay").file("replay.csv"))
              if r["rmse_reduction_pct"] is not None and not math.isnan(r["rmse_reduction_pct"])]
    if replay:
        made["replay"] = build_replay(replay, out)
    index = {name: sorted(p.relative_to(ctx.out).as_posix() for p in paths) for name, paths in made.items()}
    ctx.output("figures.json").write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    ctx.count("figures", len(index))
    for name, files in index.items():
        ctx.require(f"{name} has png+svg+spec", {f.rsplit(".", 1)[-1] for f in files} >= {"png", "svg", "json"},
                    f"{name}: files {files}")
