"""`plan` stage: the fleet planner on the evaluated grid (beyond the paper): with a server budget in
VLA calls/s, which mixture of local fractions per task maximizes fleet success; and the smallest
server that keeps every task at >= 95 % retention."""
from __future__ import annotations

from ulap.analysis.planner import format_plan, grid_options
from ulap.io.tables import PLAN, SUMMARY
from ulap.jobs.plan import plan_job


def run(ctx):
    p = ctx.params["plan"]
    if not p["robots"]:
        ctx.output("plan.txt").write_text("no example fleet configured ([plan] robots is empty)\n")
        PLAN.write(ctx.output("plan.csv"), [])
        return
    rows = SUMMARY.read(ctx.input("evaluate").file("summary.csv"))
    options = grid_options([r for r in rows if r["task"] in p["robots"]], families=p["families"])
    missing = sorted(set(p["robots"]) - set(options))
    if missing:
        raise ValueError(f"plan.robots: tasks {missing} were not evaluated (evaluated: {sorted(options)})")
    # solved in a worker that is closed after (cvxpy stays in no long-lived process)
    (solved,) = ctx.map(plan_job, [{"options": options, "robots": dict(p["robots"]), "capacity": p["capacity"],
                                   "decision_rate": p["decision_rate"], "retention": p["retention"]}],
                        desc="fleet plan", retire=True)
    plan, floor = solved["plan"], solved["floor"]
    text = format_plan(plan, p["decision_rate"], floor, p["retention"])
    ctx.output("plan.txt").write_text(text + "\n")
    out = []
    for task, weights in plan.weights.items():
        for cond, w in sorted(weights.items()):
            out.append({"task": task, "robots": plan.robots[task], "condition": cond, "weight": w,
                        "task_success": plan.success[task], "task_calls_per_s": plan.load[task]})
    PLAN.write(ctx.output("plan.csv"), out)
    total = sum(plan.load.values())
    ctx.require("plan within capacity", total <= p["capacity"] + 1e-6, f"load {total} > capacity {p['capacity']}")
    for task, weights in plan.weights.items():
        ctx.check(f"{task} mixture weights sum to 1", 1.0, sum(weights.values()), tol=1e-6)
    ctx.count("fleet_success", plan.fleet_success)
    ctx.count("min_capacity_for_retention", floor.total_load)
