"""Fleet planner (`ulap plan`, beyond the paper): which local fraction per task for a shared VLA server.

From the evaluated grid (evaluate's summary.csv: per task, success rate and VLA calls of every condition),
a fleet (robots per task, all deciding at `decision_rate` Hz) and a server capacity in VLA calls per
second, choose for each task a mixture (convex combination) over its evaluated settings - `vla_only`
(rho 0, one call per decision) and the `single`/`ensemble` fixed-schedule fractions - that maximizes
robot-weighted fleet success subject to the server load

    load = decision_rate * sum_task robots_task * sum_option w_option * calls_per_decision_option <= capacity.

This is a linear program over the mixture weights, solved with cvxpy + HiGHS; ties are broken by the
least load. Also: the smallest capacity that keeps every task at >= 95 % retention (success / VLA-only
success of that task), another LP.
calls_per_decision = vla_calls / decisions when the grid has a `decisions` column, else
vla_calls / vla_calls_baseline (= 1 - call_reduction, App. B "Metrics"), i.e. relative to VLA-only, which
calls once per decision; that assumes both condition and reference episodes make as many decisions.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass
from fractions import Fraction
from typing import Iterable, Mapping, Sequence

import numpy as np

from ulap.analysis.offline.oracle import silence_highs_banner
from ulap.analysis.summary import RETENTION_BAR

DEFAULT_FAMILIES = ("single", "ensemble")
DEFAULT_RETENTION = RETENTION_BAR  # App. B: the green band
VLA_ONLY = "vla_only"
_WEIGHT_EPS = 1e-6  # weights below this (LP tolerance residue) are dropped


class PlanInfeasible(ValueError):
    """The server cannot carry the fleet even with every robot at its lowest-call setting."""


@dataclass(frozen=True)
class Option:
    condition: str
    family: str
    rho: Fraction           # 0 for vla_only
    success: float          # success rate of this task under this condition
    calls_per_decision: float


@dataclass(frozen=True)
class Plan:
    weights: dict[str, dict[str, float]]   # task -> condition -> mixture weight (zero weights omitted)
    robots: dict[str, int]
    success: dict[str, float]              # task -> predicted success rate
    load: dict[str, float]                 # task -> VLA calls per second
    fleet_success: float                   # robot-weighted
    total_load: float
    capacity: float | None

    def to_dict(self) -> dict:
        return {"weights": self.weights, "robots": self.robots, "success": self.success, "load": self.load,
                "fleet_success": self.fleet_success, "total_load": self.total_load, "capacity": self.capacity}


def _float(row: Mapping, field: str, where: str) -> float:
    try:
        value = float(str(row.get(field, "")).strip())
    except ValueError:
        raise ValueError(f"{where}: {field}: expected a number, got {row.get(field)!r}") from None
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"{where}: {field}: expected a finite number >= 0, got {row.get(field)!r}")
    return value


def read_grid(path: str) -> list[dict]:
    """Rows of an evaluate summary.csv."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: cannot read summary grid ({exc.__class__.__name__}: {exc})") from None
    need = {"condition", "family", "rho", "task", "success_rate", "vla_calls", "vla_calls_baseline"}
    if not rows or need - set(rows[0]):
        raise ValueError(f"{path}: expected a summary.csv with columns {sorted(need)}")
    return rows


def grid_options(rows: Iterable[Mapping], families: Sequence[str] = DEFAULT_FAMILIES) -> dict[str, list[Option]]:
    """task -> options (vla_only first, then by family order and rho) from summary rows; task 'ALL' ignored."""
    out: dict[str, dict[str, Option]] = {}
    for num, row in enumerate(rows, start=2):
        family, task, cond = str(row.get("family", "")), str(row.get("task", "")), str(row.get("condition", ""))
        if task == "ALL" or (family != VLA_ONLY and family not in families):
            continue
        where = f"summary row {num} ({cond}, {task})"
        success = _float(row, "success_rate", where)
        if family == VLA_ONLY:
            rho, calls = Fraction(0), 1.0
        else:
            try:
                rho = Fraction(str(row.get("rho", "")).strip() or "0")
            except (ValueError, ZeroDivisionError):
                raise ValueError(f"{where}: rho: expected a fraction, got {row.get('rho')!r}") from None
            if str(row.get("decisions", "")).strip():
                den = _float(row, "decisions", where)
            else:
                den = _float(row, "vla_calls_baseline", where)
            if den <= 0:
                raise ValueError(f"{where}: expected a positive decisions or vla_calls_baseline count")
            calls = _float(row, "vla_calls", where) / den
        if success > 1:
            raise ValueError(f"{where}: success_rate: expected a rate in [0, 1], got {success}")
        if cond in out.setdefault(task, {}):
            raise ValueError(f"{where}: duplicate condition {cond!r} for task {task!r}")
        out[task][cond] = Option(cond, family, rho, success, calls)
    order = {f: i for i, f in enumerate([VLA_ONLY, *families])}
    return {task: sorted(opts.values(), key=lambda o: (order[o.family], o.rho, o.condition))
            for task, opts in sorted(out.items())}


def parse_robots(text: str) -> dict[str, int]:
    """'TASK=N,TASK=N' -> {task: N}."""
    robots: dict[str, int] = {}
    for part in [p.strip() for p in str(text).split(",") if p.strip()]:
        task, sep, count = part.partition("=")
        if not sep or not task.strip() or not count.strip().isdigit():
            raise ValueError(f"--robots: expected TASK=N[,TASK=N...] with integer N >= 0, got {part!r}")
        if task.strip() in robots:
            raise ValueError(f"--robots: task {task.strip()!r} listed twice")
        robots[task.strip()] = int(count)
    if not robots or sum(robots.values()) == 0:
        raise ValueError("--robots: expected at least one robot")
    return robots


def _fleet(options: Mapping[str, list[Option]], robots: Mapping[str, int]) -> list[tuple[str, int, list[Option]]]:
    missing = [t for t in robots if t not in options]
    if missing:
        raise ValueError(f"--robots: tasks {missing} are not in the grid (grid tasks: {sorted(options)})")
    return [(t, robots[t], options[t]) for t in sorted(robots) if robots[t] > 0]


def minimum_load(options: Mapping[str, list[Option]], robots: Mapping[str, int], decision_rate: float) -> float:
    """VLA calls/s with every robot at its task's lowest-call setting."""
    return float(sum(decision_rate * n * min(o.calls_per_decision for o in opts)
                     for _, n, opts in _fleet(options, robots)))


def _solve(fleet, decision_rate: float, capacity: float | None, retention: float | None) -> np.ndarray:
    """Mixture weights (all tasks' options stacked). With `capacity`: max fleet success s.t. load <= capacity,
    then least load at that success. With `retention`: least load s.t. every task keeps that retention."""
    import cvxpy as cp


    sizes = [len(opts) for _, _, opts in fleet]
    n_total = sum(n for _, n, _ in fleet)
    succ = np.concatenate([[o.success * n / n_total for o in opts] for _, n, opts in fleet])
    load = np.concatenate([[o.calls_per_decision * n * decision_rate for o in opts] for _, n, opts in fleet])
    x = cp.Variable(sum(sizes), nonneg=True)
    cons, start = [], 0
    for (_, _, opts), size in zip(fleet, sizes):
        cons.append(cp.sum(x[start:start + size]) == 1)
        if retention is not None:
            ref = [o.success for o in opts if o.family == VLA_ONLY]
            s = np.array([o.success for o in opts])
            cons.append(s @ x[start:start + size] >= retention * ref[0])
        start += size
    silence_highs_banner()
    if capacity is not None:
        first = cp.Problem(cp.Maximize(succ @ x), cons + [load @ x <= capacity])
        first.solve(solver=cp.HIGHS)
        if first.status != cp.OPTIMAL:
            raise PlanInfeasible(f"plan: HiGHS returned {first.status} at capacity {capacity:g} calls/s")
        cons = cons + [succ @ x >= first.value - 1e-9 * max(1.0, abs(first.value))]
    second = cp.Problem(cp.Minimize(load @ x), cons)
    second.solve(solver=cp.HIGHS)
    if second.status != cp.OPTIMAL:
        raise PlanInfeasible(f"plan: HiGHS returned {second.status}")
    return np.asarray(x.value, dtype=np.float64)


def _plan(fleet, w: np.ndarray, decision_rate: float, capacity: float | None) -> Plan:
    weights, success, load, robots, start = {}, {}, {}, {}, 0
    for task, n, opts in fleet:
        part = np.clip(w[start:start + len(opts)], 0.0, None)
        part[part < _WEIGHT_EPS] = 0.0
        part = part / part.sum()
        start += len(opts)
        weights[task] = {o.condition: float(p) for o, p in zip(opts, part) if p > 0}
        success[task] = float(sum(p * o.success for o, p in zip(opts, part)))
        load[task] = float(decision_rate * n * sum(p * o.calls_per_decision for o, p in zip(opts, part)))
        robots[task] = n
    n_total = sum(robots.values())
    fleet_success = float(sum(robots[t] * success[t] for t in robots) / n_total)
    return Plan(weights, robots, success, load, fleet_success, float(sum(load.values())), capacity)


def plan_fleet(options: Mapping[str, list[Option]], robots: Mapping[str, int], capacity: float,
               decision_rate: float) -> Plan:
    """Success-maximizing mixtures under the server capacity; PlanInfeasible names the minimum capacity."""
    if not capacity > 0 or not decision_rate > 0:
        raise ValueError(f"--capacity and --decision-rate: expected positive numbers, got {capacity}, {decision_rate}")
    fleet = _fleet(options, robots)
    floor = minimum_load(options, robots, decision_rate)
    if capacity < floor * (1 - 1e-12):
        raise PlanInfeasible(f"capacity {capacity:g} VLA calls/s is below the minimum feasible {floor:.4g} calls/s "
                             f"(every robot at its lowest-call setting at {decision_rate:g} Hz)")
    return _plan(fleet, _solve(fleet, decision_rate, capacity, None), decision_rate, capacity)


def min_capacity_for_retention(options: Mapping[str, list[Option]], robots: Mapping[str, int],
                               decision_rate: float, retention: float = DEFAULT_RETENTION) -> Plan:
    """Least-load mixtures keeping every task at >= `retention` of its VLA-only success; total_load is the
    smallest server capacity that does so."""
    fleet = _fleet(options, robots)
    for task, _, opts in fleet:
        if not any(o.family == VLA_ONLY for o in opts):
            raise ValueError(f"grid: task {task!r} has no vla_only row (needed for retention)")
    return _plan(fleet, _solve(fleet, decision_rate, None, retention), decision_rate, None)


def format_plan(plan: Plan, decision_rate: float, retention_plan: Plan | None = None,
                retention: float = DEFAULT_RETENTION) -> str:
    lines = [f"fleet plan: {sum(plan.robots.values())} robots at {decision_rate:g} Hz, "
             f"server capacity {plan.capacity:g} VLA calls/s",
             f"{'task':<24} {'robots':>6} {'success':>8} {'calls/s':>9}  mixture"]
    for task in plan.robots:
        mix = " + ".join(f"{w:.3f} {c}" for c, w in plan.weights[task].items())
        lines.append(f"{task:<24} {plan.robots[task]:>6} {plan.success[task]:>8.4f} {plan.load[task]:>9.3f}  {mix}")
    lines.append(f"predicted fleet success (robot-weighted): {plan.fleet_success:.4f}; "
                 f"server load {plan.total_load:.3f} of {plan.capacity:g} calls/s")
    if retention_plan is not None:
        lines.append(f"smallest server keeping every task at >= {100 * retention:g}% retention: "
                     f"{retention_plan.total_load:.3f} calls/s (fleet success {retention_plan.fleet_success:.4f})")
    return "\n".join(lines)
