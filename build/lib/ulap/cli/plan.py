"""`ulap plan --grid SUMMARY.csv --capacity CALLS_PER_S --robots TASK=N,... --decision-rate HZ`: the fleet
planner (beyond the paper): which mixture of local fractions per task under a server budget."""
from __future__ import annotations

import json
from typing import Iterable

from ulap.analysis.planner import (
    DEFAULT_FAMILIES,
    DEFAULT_RETENTION,
    format_plan,
    grid_options,
    min_capacity_for_retention,
    parse_robots,
    plan_fleet,
    read_grid,
)
from ulap.cli.common import ToolParser, run_tool


def cli_main(argv: Iterable[str] | None = None) -> int:
    p = ToolParser(prog="ulap plan", description="Choose local fractions per task for a shared VLA server.")
    p.add_argument("--grid", required=True, help="evaluate summary.csv")
    p.add_argument("--capacity", required=True, type=float, help="server capacity in VLA calls per second")
    p.add_argument("--robots", required=True, help="robots per task, TASK=N[,TASK=N...]")
    p.add_argument("--decision-rate", type=float, default=1.25,
                   help="chunk decisions per second per robot (default 1.25: 20 Hz control, H = 16)")
    p.add_argument("--families", default=",".join(DEFAULT_FAMILIES),
                   help="condition families to mix besides vla_only (default single,ensemble)")
    p.add_argument("--retention", type=float, default=DEFAULT_RETENTION, help="retention floor (default 0.95)")
    p.add_argument("--json", help="also write the plan as JSON to this file")

    def body(args) -> int:
        if not 0 < args.retention <= 1:
            raise ValueError(f"--retention: expected a value in (0, 1], got {args.retention}")
        families = [f.strip() for f in args.families.split(",") if f.strip()]
        options = grid_options(read_grid(args.grid), families)
        robots = parse_robots(args.robots)
        plan = plan_fleet(options, robots, args.capacity, args.decision_rate)
        keep = min_capacity_for_retention(options, robots, args.decision_rate, args.retention)
        print(format_plan(plan, args.decision_rate, keep, args.retention))
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump({"plan": plan.to_dict(), "retention_plan": keep.to_dict(), "retention": args.retention,
                           "decision_rate": args.decision_rate}, fh, indent=2, sort_keys=True)
        return 0
    return run_tool("ulap plan", p, body, argv)
