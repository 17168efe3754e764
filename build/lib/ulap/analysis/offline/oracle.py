"""Oracle routing bound: the best schedule for one recorded trajectory (beyond the paper).

Given ULAP's per-decision squared error if local (`ulap.analysis.offline.replay.decision_errors`), choose the V/L string
that minimizes the summed error of local decisions subject to
  * the initial decision is VLA (paper §3 / App. D "Credit-based scheduling"),
  * the same number of VLA calls as fixed scheduling makes over the same decisions,
  * the gap limit G = ceil(gamma / (1 - rho)) of the credit scheduler (App. D).
The credit scheduler guarantees that after every VLA call (regular, early, or the initial one) the next
VLA call comes within G decisions: after an early call the balance is at least q - G a, and G a more
credits force a regular call; after a regular call the balance is >= 0 and ceil(q / a) <= G decisions
suffice. So its schedules never contain G consecutive local decisions, and that is the constraint here:
every window of G consecutive decisions holds at least one VLA call. At rho = 1 there is no gap limit.
Solved exactly as a mixed-integer program with cvxpy + HiGHS (HiGHS ships with cvxpy 1.9.3).
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np

from ulap.control.schedulers import CreditScheduler, fixed_schedule

_BANNER = {"done": False}
_PROBLEMS: dict[tuple[int, int | None], tuple] = {}  # (decisions, gap) -> compiled problem and parameters


class OracleError(ValueError):
    """The oracle program is infeasible or the solver failed."""


def silence_highs_banner() -> None:
    """HiGHS prints a copyright banner on stdout at its first use in a process; swallow it once so
    command output (e.g. `ulap plan`) stays clean."""
    if _BANNER["done"]:
        return
    import highspy
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    _BANNER["done"] = True


def gap_limit(rho, gamma: float = 1.2) -> int | None:
    """G = ceil(gamma / (1 - rho)) in exact arithmetic (App. D); None at rho = 1 (no early calls)."""
    return CreditScheduler(rho, gamma=gamma).gap


def fixed_budget(rho, decisions: int) -> int:
    """VLA calls the fixed scheduler makes over `decisions` decisions, initial call included."""
    return fixed_schedule(rho, decisions).count("V")


def satisfies_gap(schedule: str, gap: int | None) -> bool:
    """True when no `gap` consecutive decisions are all local (always true without a gap limit)."""
    return gap is None or "L" * gap not in schedule




def _problem(d: int, gap: int | None):
    import cvxpy as cp
    key = (d, gap)
    if key not in _PROBLEMS:
        v = cp.Variable(d, boolean=True)
        cost = cp.Parameter(d, nonneg=True)
        budget = cp.Parameter(nonneg=True)
        cons = [v[0] == 1, cp.sum(v) == budget]
        if gap is not None and d >= gap:
            windows = np.zeros((d - gap + 1, d))
            for t in range(d - gap + 1):
                windows[t, t:t + gap] = 1.0
            cons.append(windows @ v >= 1)
        prob = cp.Problem(cp.Minimize(cost @ (1 - v)), cons)
        _PROBLEMS[key] = (prob, v, cost, budget)
    return _PROBLEMS[key]


def solve_oracle(errors, budget: int, gap: int | None) -> str:
    """Min-error V/L string with v_0 = V, exactly `budget` VLA calls and no `gap` consecutive L's."""
    import cvxpy as cp
    err = np.asarray(errors, dtype=np.float64)
    if err.ndim != 1 or err.size == 0 or not np.all(np.isfinite(err)) or np.any(err < 0):
        raise ValueError(f"errors: expected a non-empty 1-D array of finite non-negative errors, got {err.shape}")
    d = err.shape[0]
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or not 1 <= budget <= d:
        raise ValueError(f"budget: expected an integer in 1..{d}, got {budget!r}")
    if gap is not None and (isinstance(gap, bool) or not isinstance(gap, (int, np.integer)) or gap < 1):
        raise ValueError(f"gap: expected an integer >= 1 or None, got {gap!r}")
    if gap is not None and budget < math.ceil(d / gap):
        raise OracleError(f"oracle: {budget} VLA calls cannot cover {d} decisions with gap limit {gap}")
    if budget == d:
        return "V" * d
    silence_highs_banner()
    prob, v, cost, budget_p = _problem(d, None if gap is None else int(gap))
    scale = float(err.max())
    cost.value = err / scale if scale > 0 else err  # scaled for solver tolerances; argmin unchanged
    budget_p.value = float(budget)
    prob.solve(solver=cp.HIGHS, mip_rel_gap=0.0, mip_abs_gap=0.0, output_flag=False)  # exact optimum, not within 1e-4
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or v.value is None:
        raise OracleError(f"oracle: HiGHS returned status {prob.status} for {d} decisions, budget {budget}, gap {gap}")
    calls = np.asarray(v.value) > 0.5
    schedule = "".join("V" if c else "L" for c in calls)
    if schedule[0] != "V" or schedule.count("V") != budget or not satisfies_gap(schedule, gap):
        raise OracleError(f"oracle: solver returned an infeasible schedule {schedule}")
    return schedule


def oracle_schedule(errors, rho, gamma: float = 1.2, budget: int | None = None) -> str:
    """Best schedule for one trajectory at requested fraction rho: fixed scheduling's call budget over the
    same decisions (unless `budget` is given) and the credit scheduler's gap limit G."""
    err = np.asarray(errors, dtype=np.float64)
    if err.ndim != 1 or err.size == 0:
        raise ValueError(f"errors: expected a non-empty 1-D array, got shape {err.shape}")
    gap = gap_limit(rho, gamma)
    calls = fixed_budget(rho, err.shape[0]) if budget is None else budget
    return solve_oracle(err, calls, gap)
