"""Fleet planner (`ulap plan`): LPs with hand-computed optima, infeasible capacity, CLI."""
import csv
import json
from fractions import Fraction

import pytest

from ulap.analysis.planner import (
    Option,
    PlanInfeasible,
    grid_options,
    min_capacity_for_retention,
    minimum_load,
    parse_robots,
    plan_fleet,
)
from ulap.cli.plan import cli_main

FIELDS = ["condition", "family", "rho", "members", "task", "episodes", "successes", "success_rate", "retention",
          "vla_calls", "vla_calls_baseline", "call_reduction"]


def opt(cond, success, calls):
    family = "vla_only" if cond == "vla_only" else "single"
    return Option(cond, family, Fraction(0) if family == "vla_only" else Fraction(cond[-3:]), success, calls)


ONE_TASK = {"lift": [opt("vla_only", 0.9, 1.0), opt("single_rho0.5", 0.85, 0.5), opt("single_rho0.9", 0.6, 0.1)]}
TWO_TASKS = {"A": [opt("vla_only", 0.9, 1.0), opt("single_rho0.8", 0.5, 0.2)],
             "B": [opt("vla_only", 0.9, 1.0), opt("single_rho0.8", 0.85, 0.2)]}


def test_single_task_mixture_on_the_concave_hull():
    # (calls, success) = (0.1, 0.6), (0.5, 0.85), (1, 0.9); 10 robots at 1 Hz, 7.5 calls/s -> 0.75 per decision:
    # half vla_only, half rho 0.5 -> success 0.875
    plan = plan_fleet(ONE_TASK, {"lift": 10}, capacity=7.5, decision_rate=1.0)
    assert plan.weights["lift"] == pytest.approx({"vla_only": 0.5, "single_rho0.5": 0.5})
    assert plan.fleet_success == pytest.approx(0.875) and plan.total_load == pytest.approx(7.5)
    roomy = plan_fleet(ONE_TASK, {"lift": 10}, capacity=100.0, decision_rate=1.0)
    assert roomy.weights["lift"] == {"vla_only": 1.0} and roomy.total_load == pytest.approx(10.0)


def test_capacity_goes_to_the_task_that_gains_most_per_call():
    # both start at 0.2 calls/decision (load 0.4); the extra 0.8 calls/s buys 0.4 success on A, 0.05 on B
    plan = plan_fleet(TWO_TASKS, {"A": 1, "B": 1}, capacity=1.2, decision_rate=1.0)
    assert plan.weights == {"A": {"vla_only": pytest.approx(1.0)}, "B": {"single_rho0.8": pytest.approx(1.0)}}
    assert plan.fleet_success == pytest.approx((0.9 + 0.85) / 2)
    # robot weighting: with 4 robots on B and the same decision rate the budget is shared by count
    assert minimum_load(TWO_TASKS, {"A": 1, "B": 4}, 2.0) == pytest.approx(2.0 * 5 * 0.2)


def test_smallest_server_for_95_percent_retention():
    # A needs w 0.9 + (1 - w) 0.5 >= 0.855 -> w = 0.8875 -> 0.91 calls/decision;
    # B needs w 0.9 + (1 - w) 0.85 >= 0.855 -> w = 0.1 -> 0.28 calls/decision
    keep = min_capacity_for_retention(TWO_TASKS, {"A": 1, "B": 1}, decision_rate=1.0)
    assert keep.load["A"] == pytest.approx(0.91) and keep.load["B"] == pytest.approx(0.28)
    assert keep.total_load == pytest.approx(1.19)
    assert keep.success["A"] == pytest.approx(0.855) and keep.success["B"] == pytest.approx(0.855)


def test_infeasible_capacity_names_the_minimum():
    with pytest.raises(PlanInfeasible, match=r"minimum feasible 0\.4 calls/s"):
        plan_fleet(TWO_TASKS, {"A": 1, "B": 1}, capacity=0.3, decision_rate=1.0)


def write_grid(path, decisions=False):
    rows = [  # calls per decision from vla_calls / vla_calls_baseline unless a decisions column is present
        ("vla_only", "vla_only", "", "lift", 0.9, 100, 100), ("single_rho0.5", "single", "0.5", "lift", 0.85, 50, 100),
        ("single_rho0.9", "single", "0.9", "lift", 0.6, 10, 100), ("ensemble_rho0.9", "ensemble", "0.9", "lift", 0.7, 10, 100),
        ("sp_vla_official", "sp_vla", "", "lift", 0.99, 1, 100), ("single_rho0.5", "single", "0.5", "ALL", 0.1, 1, 100),
    ]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=FIELDS + (["decisions"] if decisions else []), extrasaction="ignore")
        w.writeheader()
        for cond, fam, rho, task, s, calls, base in rows:
            w.writerow({"condition": cond, "family": fam, "rho": rho, "task": task, "success_rate": s,
                        "vla_calls": calls, "vla_calls_baseline": base, "decisions": 200})
    return str(path)


def test_grid_options_from_summary(tmp_path):
    from ulap.analysis.planner import read_grid
    opts = grid_options(read_grid(write_grid(tmp_path / "s.csv")))
    assert [o.condition for o in opts["lift"]] == ["vla_only", "single_rho0.5", "single_rho0.9", "ensemble_rho0.9"]
    assert [o.calls_per_decision for o in opts["lift"]] == [1.0, 0.5, 0.1, 0.1]  # sp_vla and ALL left out
    with_dec = grid_options(read_grid(write_grid(tmp_path / "d.csv", decisions=True)), ["single"])
    assert [o.calls_per_decision for o in with_dec["lift"]] == [1.0, 0.25, 0.05]


def test_cli_prints_plan_and_retention_server(tmp_path, capsys):
    grid = write_grid(tmp_path / "s.csv")
    out_json = tmp_path / "plan.json"
    rc = cli_main(["--grid", grid, "--capacity", "15", "--robots", "lift=10", "--decision-rate", "2",
                   "--families", "single", "--json", str(out_json)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "predicted fleet success (robot-weighted): 0.8750" in text     # 15 / (10 * 2) = 0.75 per decision
    # 0.855 = 0.1 vla_only + 0.9 rho0.5 -> 0.55 calls per decision * 20 decisions/s
    assert ">= 95% retention: 11.000 calls/s (fleet success 0.8550)" in text
    assert json.loads(out_json.read_text())["plan"]["weights"]["lift"] == pytest.approx(
        {"vla_only": 0.5, "single_rho0.5": 0.5})


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    grid = write_grid(tmp_path / "s.csv")
    assert cli_main(["--grid", grid, "--capacity", "1", "--robots", "lift=10", "--decision-rate", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "minimum feasible 2 calls/s" in err
    assert cli_main(["--grid", grid, "--capacity", "10", "--robots", "stack=1", "--decision-rate", "2"]) == 2
    assert "not in the grid" in capsys.readouterr().err
    assert cli_main(["--grid", str(tmp_path / "missing.csv"), "--capacity", "1", "--robots", "a=1",
                     "--decision-rate", "1"]) == 2
    with pytest.raises(ValueError, match="TASK=N"):
        parse_robots("lift:3")
