"""Figure builders (no matplotlib): Vega-Lite specs rendered offline to SVG and PNG.

Each builder takes rows (list of dicts, csv strings accepted) and an output directory,
and returns the list of files written (<name>.vl.json, <name>.svg, <name>.png, ...).
"""
from .bars import build_costs, build_latency, build_replay, condition_label
from .common import render, write_figure
from .frontier import (
           build_baselines,
           build_benchmarks_frontier,
           build_frontier,
           build_longer_chunk,
           frontier_panel,
)

__all__ = ["build_frontier", "build_baselines", "build_benchmarks_frontier", "build_longer_chunk", "build_latency",
           "build_costs", "build_replay", "frontier_panel", "condition_label", "render",
           "write_figure"]
