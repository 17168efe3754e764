"""Summary tables (App. B "Metrics", App. D/E statistics) and the evaluate-stage consistency checks."""
import csv
import io
import random

import pytest
from scipy.stats import binomtest

from ulap.analysis.summary import (
    COMPARE_COLUMNS,
    EPISODE_COLUMNS,
    LATENCY_COLUMNS,
    LONGER_CHUNK_COLUMNS,
    SUMMARY_COLUMNS,
    all_comparisons,
    check_evaluation,
    compare_reruns,
    latency_table,
    longer_chunk_table,
    paired_comparisons,
    summarize,
)
from ulap.control.schedulers import credit_schedule, fixed_schedule, replay_schedule

KIND = {"vla_only": "vla_only", "longer_chunk": "vla_only", "latency_vla_only": "vla_only",
        "single": "fixed", "ensemble": "fixed", "latency_ulap": "fixed"}


def episode(task, init, cond, family, rho, success, decisions, members=1, delay=0, horizon=8, seed=None,
            schedule=None):
    sched = schedule or replay_schedule(KIND[family], rho, decisions)
    return {"task": task, "init_id": str(init), "condition": cond, "family": family, "rho": rho or "",
            "members": members, "delay_steps": delay, "exec_horizon": horizon,
            "seed": 1000 + init if seed is None else seed, "success": success, "steps": 8 * decisions,
            "vla_calls": sched.count("V"), "local_calls": sched.count("L"), "decisions": len(sched),
            "schedule": sched, "infra_failure": 0,
            "risk_evals": sched[1:].count("V") if family in ("risk", "risk_ensemble") else 0}


def hand_rows():
    """One task, four initial states (hand-worked values in the tests below)."""
    rows = []
    for i, (s, d) in enumerate(zip([1, 1, 1, 0], [5, 5, 6, 8])):
        rows.append(episode("lift", i, "vla_only", "vla_only", None, s, d, members=0))
    for i, (s, d) in enumerate(zip([1, 0, 1, 1], [5, 6, 6, 8])):
        rows.append(episode("lift", i, "single_rho0.5", "single", "0.5", s, d))
    for i, s in enumerate([0, 0, 1, 0]):
        rows.append(episode("lift", i, "single_rho1.0", "single", "1.0", s, 5))
    for i, s in enumerate([1, 1, 1, 1]):
        rows.append(episode("lift", i, "ensemble_rho1.0", "ensemble", "1.0", s, 5, members=2))
    return rows


def by_key(rows):
    return {(r["condition"], r["task"]): r for r in rows}


def test_summary_hand_worked():
    s = by_key(summarize(hand_rows()))
    assert [r["task"] for r in summarize(hand_rows())][:2] == ["lift", "ALL"]
    base = s[("vla_only", "lift")]
    assert (base["successes"], base["vla_calls"], base["vla_calls_baseline"]) == (3, 24, 24)
    assert base["retention"] == 1.0 and base["call_reduction"] == 0.0 and base["mcnemar_p"] == ""
    half = s[("single_rho0.5", "lift")]
    # schedules VLVLV, VLVLVL, VLVLVL, VLVLVLVL -> 3 + 3 + 3 + 4 = 13 VLA calls of 24
    assert half["vla_calls"] == 13 and half["call_reduction"] == pytest.approx(11 / 24, abs=1e-15)
    assert half["success_rate"] == 0.75 and half["retention"] == 1.0
    assert (half["mcnemar_b"], half["mcnemar_c"], half["mcnemar_p"]) == (1, 1, 1.0)
    one = s[("single_rho1.0", "lift")]
    assert one["vla_calls"] == 4 and one["call_reduction"] == pytest.approx(5 / 6, abs=1e-15)
    assert one["retention"] == pytest.approx(1 / 3, abs=1e-15)
    assert (one["mcnemar_b"], one["mcnemar_c"], one["mcnemar_p"]) == (0, 2, 0.5)
    # Holm over the single family's two fractions: sorted 0.5 * 2 = 1.0, then 1.0
    assert one["holm_p"] == 1.0 and half["holm_p"] == 1.0
    ens = s[("ensemble_rho1.0", "ALL")]
    assert ens["retention"] == pytest.approx(4 / 3) and (ens["mcnemar_b"], ens["mcnemar_c"]) == (1, 0)
    assert ens["holm_p"] == ens["mcnemar_p"] == 1.0  # a family of one
    lo, hi = binomtest(3, 4).proportion_ci(method="wilson")
    assert half["wilson_low"] == pytest.approx(lo, abs=1e-12) and half["wilson_high"] == pytest.approx(hi, abs=1e-12)
    assert set(half) == set(SUMMARY_COLUMNS)


def test_single_vs_ensemble_hand_worked():
    rows = paired_comparisons(hand_rows())
    assert [r["task"] for r in rows] == ["lift", "ALL"]  # only rho 1.0 is shared
    r = rows[0]
    assert set(r) == set(COMPARE_COLUMNS)
    assert (r["condition_a"], r["condition_b"], r["rho"]) == ("single_rho1.0", "ensemble_rho1.0", "1.0")
    assert (r["successes_a"], r["successes_b"], r["a_wins"], r["b_wins"]) == (1, 4, 0, 3)
    assert r["mcnemar_p"] == 0.25 and r["holm_p"] == 0.25  # 2 * (1/2)^3


def grid_rows(seed=3, tasks=("lift", "stack", "can"), inits=12, risks_out=None):
    """A full synthetic grid with random outcomes and episode lengths (deterministic per seed)."""
    rnd = random.Random(seed)
    rows = []
    conds = [("vla_only", "vla_only", None, 0), ("longer_chunk_H16", "longer_chunk", None, 0)]
    conds += [(f"{fam}_rho{r}", fam, r, 1 if fam == "single" else 2)
              for fam in ("single", "ensemble") for r in ("0.2", "0.5", "0.8", "1.0")]
    for task in tasks:
        for i in range(inits):
            for cond, fam, rho, members in conds:
                horizon = 16 if fam == "longer_chunk" else 8
                rows.append(episode(task, i, cond, fam, rho, int(rnd.random() < 0.7), rnd.randint(3, 30),
                                    members=members, horizon=horizon))
            risks = [rnd.random() for _ in range(rnd.randint(2, 30))]
            if risks_out is not None:
                risks_out[("risk_rho0.5", task, str(i))] = risks
            rows.append(episode(task, i, "risk_rho0.5", "risk", "0.5", int(rnd.random() < 0.7), 0,
                                schedule=credit_schedule("0.5", risks)))
    for i in range(inits):  # latency runs on one dynamic task
        for cond, fam, rho in [("latency_vla_only_k3", "latency_vla_only", None),
                               ("latency_ulap_rho0.5_k3", "latency_ulap", "0.5")]:
            rows.append(episode("lift_dynamic", i, cond, fam, rho, int(rnd.random() < 0.6), rnd.randint(3, 30),
                                delay=3))
    return rows


EXPECTED_TASKS = {"latency_vla_only": ["lift_dynamic"], "latency_ulap": ["lift_dynamic"]}


def expected_tasks():
    return {**{f: ["lift", "stack", "can"] for f in ("vla_only", "longer_chunk", "single", "ensemble", "risk")},
            **EXPECTED_TASKS}


def tables(rows):
    return dict(summary_rows=summarize(rows), compare_rows=all_comparisons(rows),
                latency_rows=latency_table(rows), longer_chunk_rows=longer_chunk_table(rows))


def test_summary_matches_independent_recomputation():
    rows = grid_rows()
    summary = summarize(rows)
    assert len(summary) == 11 * 4 + 2 * 2  # 11 main conditions x (3 tasks + ALL), 2 latency x (1 + ALL)
    for s in summary:
        eps = [r for r in rows if r["condition"] == s["condition"] and s["task"] in (r["task"], "ALL")]
        ref_cond = "latency_vla_only_k3" if s["family"].startswith("latency") else "vla_only"
        ref = {(r["task"], r["init_id"]): r for r in rows if r["condition"] == ref_cond}
        pairs = [(e, ref[(e["task"], e["init_id"])]) for e in eps]
        n, k = len(eps), sum(e["success"] for e in eps)
        assert (s["episodes"], s["successes"]) == (n, k)
        lo, hi = binomtest(k, n).proportion_ci(method="wilson")
        assert abs(s["wilson_low"] - lo) < 1e-12 and abs(s["wilson_high"] - hi) < 1e-12
        calls, ref_calls = sum(e["vla_calls"] for e in eps), sum(r["vla_calls"] for _, r in pairs)
        assert s["call_reduction"] == pytest.approx(1 - calls / ref_calls, abs=1e-15)
        assert s["retention"] == pytest.approx(k / sum(r["success"] for _, r in pairs), abs=1e-15)
        if s["condition"] != ref_cond:
            b = sum(e["success"] > r["success"] for e, r in pairs)
            c = sum(e["success"] < r["success"] for e, r in pairs)
            expected = 1.0 if b + c == 0 else binomtest(b, b + c).pvalue
            assert (s["mcnemar_b"], s["mcnemar_c"]) == (b, c)
            assert s["mcnemar_p"] == pytest.approx(expected, rel=1e-9)
            assert s["holm_p"] >= s["mcnemar_p"]
    assert summarize(list(reversed(rows))) == summary  # independent of row order


def test_latency_and_longer_chunk_tables():
    rows = grid_rows()
    lat = latency_table(iter(rows))  # any iterable of rows
    assert [r["condition"] for r in lat] == ["latency_vla_only_k3", "latency_ulap_rho0.5_k3"]
    assert all(set(r) == set(LATENCY_COLUMNS) and r["delay_steps"] == 3 and r["episodes"] == 12 for r in lat)
    assert lat[0]["mcnemar_p"] == "" and 0 < lat[1]["mcnemar_p"] <= 1
    lc = longer_chunk_table(rows)
    assert [(r["condition"], r["exec_horizon"]) for r in lc] == [("vla_only", 8), ("longer_chunk_H16", 16)]
    assert all(set(r) == set(LONGER_CHUNK_COLUMNS) for r in lc) and lc[0]["call_reduction"] == 0.0
    base = sum(r["vla_calls"] for r in rows if r["condition"] == "vla_only")
    long = sum(r["vla_calls"] for r in rows if r["condition"] == "longer_chunk_H16")
    assert lc[1]["call_reduction"] == pytest.approx(1 - long / base, abs=1e-15)


def to_csv_rows(rows, columns):
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    return list(csv.DictReader(io.StringIO(buf.getvalue())))


def test_check_evaluation_passes_typed_and_csv():
    rows = grid_rows()
    assert check_evaluation(rows, expected_tasks=expected_tasks(), expected_inits=12, **tables(rows)) == []
    cols = {"summary_rows": SUMMARY_COLUMNS, "compare_rows": COMPARE_COLUMNS, "latency_rows": LATENCY_COLUMNS,
            "longer_chunk_rows": LONGER_CHUNK_COLUMNS}
    csv_tables = {name: to_csv_rows(t, cols[name]) for name, t in tables(rows).items()}
    csv_rows = to_csv_rows(rows, EPISODE_COLUMNS)
    assert check_evaluation(csv_rows, expected_tasks=expected_tasks(), expected_inits=list(range(12)),
                            **csv_tables) == []


def _failures(rows, summary=None, **kw):
    summary = summarize(grid_rows()) if summary is None else summary
    return check_evaluation(rows, summary, expected_tasks(), 12, **kw)


def test_check_catches_missing_episode():
    rows = [r for r in grid_rows() if not (r["condition"] == "single_rho0.5" and r["init_id"] == "4")]
    fails = _failures(rows)
    assert any(f.startswith("episodes per condition: single_rho0.5") and "found 33" in f for f in fails)
    assert any(f.startswith("pairing") for f in fails)


def test_check_catches_call_mismatch_and_replay():
    rows = grid_rows()
    rows[5] = {**rows[5], "vla_calls": rows[5]["vla_calls"] + 1}
    assert any(f.startswith("calls add up") for f in _failures(rows))
    rows = grid_rows()
    i = next(i for i, r in enumerate(rows) if r["condition"] == "single_rho0.5" and r["decisions"] > 3)
    s = rows[i]["schedule"]
    rows[i] = {**rows[i], "schedule": s[0] + s[2] + s[1] + s[3:]}  # same counts, wrong order
    fails = _failures(rows)
    assert len(fails) == 1 and fails[0].startswith("schedule replay: single_rho0.5") and "decision 1" in fails[0]
    rows = grid_rows()
    i = next(i for i, r in enumerate(rows) if r["condition"] == "vla_only")
    rows[i] = {**rows[i], "schedule": "L" + rows[i]["schedule"][1:], "vla_calls": rows[i]["vla_calls"] - 1,
               "local_calls": 1}
    assert any(f.startswith("schedule replay: vla_only") for f in _failures(rows))


def test_check_catches_summary_drift():
    rows = grid_rows()
    summary = summarize(rows)
    summary[3] = {**summary[3], "success_rate": summary[3]["success_rate"] + 1e-14}
    assert _failures(rows, summary) == []  # within 1e-12
    summary[3] = {**summary[3], "success_rate": summary[3]["success_rate"] + 1e-9}
    fails = _failures(rows, summary)
    assert len(fails) == 1 and fails[0].startswith("summary matches rows") and "success_rate" in fails[0]
    fails = _failures(rows, summary[:-1])
    assert any("expected, not found" in f for f in fails)


def test_check_catches_seed_and_infra_and_bad_rows():
    rows = grid_rows()
    i = next(i for i, r in enumerate(rows) if r["condition"] == "ensemble_rho0.8")
    rows[i] = {**rows[i], "seed": 7}
    assert any(f.startswith("pairing") and "seed" in f for f in _failures(rows))
    rows = grid_rows()
    rows[0] = {**rows[0], "infra_failure": 1}
    assert any(f.startswith("infra failures") for f in _failures(rows))
    assert not any(f.startswith("infra failures") for f in _failures(rows, allow_infra_failures=True))
    rows = grid_rows()
    rows[2] = {**rows[2], "success": "yes"}
    assert _failures(rows) == ["rows parse: episode row 3: success: expected an integer, got 'yes'"]
    conds = sorted({r["condition"] for r in grid_rows()})
    assert _failures(grid_rows(), expected_conditions=conds) == []
    assert _failures(grid_rows(), expected_conditions=conds + ["single_rho0.3"])[0].startswith("conditions:")
    assert check_evaluation([], [], ["lift"], 3) == ["episodes per condition: expected at least one episode "
                                                     "row, found none"]
    rows = grid_rows() + [grid_rows()[0]]
    assert _failures(rows)[0].startswith("episode identity: condition vla_only: duplicate")


def test_check_credit_replay_with_risks():
    rows = grid_rows(inits=2)
    risk_rows = [r for r in rows if r["family"] == "risk"]
    # without risks: attainability only; an impossible early call is caught
    bad = next(i for i, r in enumerate(rows) if r["family"] == "risk")
    rows[bad] = {**rows[bad], "schedule": "VVV", "vla_calls": 3, "local_calls": 0, "decisions": 3}
    fails = check_evaluation(rows, summarize(rows), expected_tasks(), 2)
    assert any(f.startswith("schedule replay: risk_rho0.5") for f in fails)
    # with the recorded risks: exact replay passes; with other risks it fails where the strings differ
    risks = {}
    rows = grid_rows(inits=2, risks_out=risks)
    assert check_evaluation(rows, summarize(rows), expected_tasks(), 2, risks=risks) == []
    zeros = {k: [0.0] * len(v) for k, v in risks.items()}
    differ = sum(r["schedule"] != fixed_schedule("0.5", r["decisions"]) for r in risk_rows)
    fails = check_evaluation(rows, summarize(rows), expected_tasks(), 2, risks=zeros)
    assert differ > 0 and len(fails) == differ and all(f.startswith("schedule replay: risk") for f in fails)


def test_compare_reruns():
    a, b = grid_rows(), grid_rows()
    assert compare_reruns(a, b) == []
    b[0] = {**b[0], "steps": b[0]["steps"] + 1}
    assert compare_reruns(a, b) == [f"rerun identical: vla_only/lift/0 steps: first run {a[0]['steps']}, "
                                    f"second {b[0]['steps']}"]


def test_summary_errors():
    rows = hand_rows()
    with pytest.raises(ValueError, match="vla_only reference"):
        summarize([r for r in rows if r["family"] != "vla_only"])
    with pytest.raises(ValueError, match="unpaired"):
        summarize(rows[1:])
    with pytest.raises(ValueError, match="family"):
        summarize(rows + [{**rows[0], "condition": "x", "family": "mystery"}])
    with pytest.raises(ValueError, match="rho is both"):
        summarize(rows + [{**rows[4], "init_id": "9", "rho": "0.25"}])


def test_risk_aware_is_compared_with_fixed_on_the_same_predictor():
    """App. D: compare.csv pairs risk_rho0.5 with single_rho0.5 (both members = 1) episode by episode."""
    rows = grid_rows()
    pairs = {(r["condition_a"], r["condition_b"]) for r in all_comparisons(rows)}
    assert ("single_rho0.5", "risk_rho0.5") in pairs and ("single_rho0.5", "ensemble_rho0.5") in pairs
    assert not any(b.startswith("risk") and not a.startswith("single") for a, b in pairs)


def test_check_counts_risk_evaluations_at_vla_decisions():
    """App. D: a credit-scheduled episode runs ULAP at every post-initial boundary, so its risk-only passes
    (risk_evals, priced by the cost model) are its post-initial VLA decisions; other families have none."""
    rows = grid_rows(inits=2)
    assert check_evaluation(rows, summarize(rows), expected_tasks(), 2) == []
    i = next(i for i, r in enumerate(rows) if r["family"] == "risk" and r["vla_calls"] > 1)
    rows[i] = {**rows[i], "risk_evals": rows[i]["risk_evals"] - 1}
    j = next(j for j, r in enumerate(rows) if r["family"] == "single")
    rows[j] = {**rows[j], "risk_evals": 1}
    fails = [f for f in check_evaluation(rows, summarize(rows), expected_tasks(), 2) if f.startswith("risk evaluations")]
    assert len(fails) == 2 and "risk_rho0.5" in fails[0] + fails[1] and "single_rho" in fails[0] + fails[1], fails
    missing = [{k: v for k, v in r.items() if k != "risk_evals"} for r in grid_rows(inits=2)]
    assert "missing columns ['risk_evals']" in check_evaluation(missing, [], expected_tasks(), 2)[0]
