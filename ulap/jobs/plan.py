"""The `plan` stage's linear programs as a worker job: cvxpy and its solvers (~115 MB once imported)
live in a worker, not in the long-lived main process."""
from __future__ import annotations

from ulap.analysis.planner import min_capacity_for_retention, plan_fleet


def plan_job(job: dict) -> dict:
    """The fleet plan under job["capacity"] and the least-load plan keeping job["retention"]
    (ulap/analysis/planner) for the options of job["options"] (task -> Option list)."""
    options, robots, rate = job["options"], job["robots"], job["decision_rate"]
    return {"plan": plan_fleet(options, robots, job["capacity"], rate),
            "floor": min_capacity_for_retention(options, robots, rate, job["retention"])}
