"""Oracle routing bound: exact MILP vs brute force, gap limit matches the credit scheduler."""
import itertools

import numpy as np
import pytest

from ulap.analysis.offline.oracle import (
    OracleError,
    fixed_budget,
    gap_limit,
    oracle_schedule,
    satisfies_gap,
    solve_oracle,
)
from ulap.analysis.offline.replay import matched_prefix_length
from ulap.control.schedulers import credit_schedule, fixed_schedule

RHOS = ["0.2", "0.5", "0.7", "0.8", "0.9", "2/3"]


def schedule_cost(schedule: str, errors) -> float:
    """Summed error of the local decisions of a V/L string."""
    err = np.asarray(errors, dtype=np.float64)
    if len(schedule) != err.shape[0]:
        raise ValueError(f"schedule: expected {err.shape[0]} decisions, got {len(schedule)}")
    local = np.frombuffer(schedule.encode(), dtype=np.uint8) == ord("L")
    return float(np.sum(err[local]))


def brute_force(errors, budget, gap):
    best = None
    for bits in itertools.product("VL", repeat=len(errors) - 1):
        s = "V" + "".join(bits)
        if s.count("V") == budget and satisfies_gap(s, gap):
            c = schedule_cost(s, errors)
            best = c if best is None else min(best, c)
    return best


def test_gap_limit_is_exact():
    assert gap_limit("0.5") == 3      # ceil(1.2 / 0.5) = ceil(2.4)
    assert gap_limit("0.8") == 6      # 1.2 / 0.2 = 6 exactly (float division would give 6.000000000000001)
    assert gap_limit("0.9") == 12
    assert gap_limit("1") is None


@pytest.mark.parametrize("rho", RHOS)
def test_milp_matches_brute_force(rho):
    rng = np.random.default_rng(RHOS.index(rho))
    for d in (1, 2, 3, 6, 9, 12):
        for _ in range(3):
            err = rng.exponential(size=d) * (rng.uniform(size=d) < 0.7)  # with exact ties at zero
            sched = oracle_schedule(err, rho)
            budget, gap = fixed_budget(rho, d), gap_limit(rho)
            assert sched[0] == "V" and sched.count("V") == budget and satisfies_gap(sched, gap)
            assert schedule_cost(sched, err) == pytest.approx(brute_force(err, budget, gap), abs=1e-12)


def test_credit_schedules_respect_the_oracle_gap_constraint():
    """The constraint is what the credit scheduler guarantees, and it is tight (runs of G - 1 occur)."""
    rng = np.random.default_rng(3)
    for rho in RHOS:
        gap, longest = gap_limit(rho), 0
        assert satisfies_gap(fixed_schedule(rho, 200), gap)
        for _ in range(100):
            risks = (rng.uniform(size=150) < rng.uniform()).astype(float).tolist()
            s = credit_schedule(rho, risks)
            assert satisfies_gap(s, gap)
            longest = max(longest, max(len(run) for run in s.split("V")))
        assert longest == gap - 1


def test_oracle_never_worse_than_any_signal_schedule():
    """On the matched prefix every credit schedule is feasible for the oracle with fixed's budget there."""
    rng = np.random.default_rng(5)
    for rho in RHOS:
        for _ in range(8):
            d = int(rng.integers(5, 40))
            err = rng.exponential(size=d)
            fixed = fixed_schedule(rho, d)
            assert schedule_cost(oracle_schedule(err, rho), err) <= schedule_cost(fixed, err) + 1e-12
            for signal in (err[1:], rng.uniform(size=d - 1), -err[1:]):
                risks = ((signal >= np.quantile(signal, 0.7)) * 0.9).tolist()
                cand = credit_schedule(rho, risks)
                k = matched_prefix_length(cand, fixed)
                best = oracle_schedule(err[:k], rho, budget=fixed[:k].count("V"))
                assert schedule_cost(best, err[:k]) <= schedule_cost(cand[:k], err[:k]) + 1e-12


def test_rho_one_keeps_only_the_initial_call():
    assert oracle_schedule([5.0, 1.0, 2.0, 3.0], "1") == "VLLL"


def test_bad_inputs():
    with pytest.raises(OracleError):
        solve_oracle(np.ones(10), budget=2, gap=3)  # 2 calls cannot cover 10 decisions with G = 3
    with pytest.raises(ValueError, match="errors"):
        oracle_schedule(np.array([1.0, -1.0]), "0.5")
    with pytest.raises(ValueError, match="budget"):
        solve_oracle(np.ones(4), budget=0, gap=None)
