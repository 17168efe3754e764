"""Cost model (paper App. B "Successful-episode inference costs" / real-robot "A6000--Jetson cost model")
on the paper's real-robot numbers, device tables, bad tables, and the latency profiler."""
from __future__ import annotations

import pytest

from ulap.analysis.costs import (
    COSTS_COLUMNS,
    DEFAULT_TABLE,
    CostProfile,
    CostTableError,
    DeviceCost,
    condition_costs,
    cost_rows,
    episode_cost,
    load_cost_table,
    measured_profile,
    profile_latency,
    reduction,
    unpriced_conditions,
)

PAPER = {  # device: (ms, J) as printed (App. B l.1277-1280, l.1496, l.1504, Table tab:jetson-single-ensemble)
    "groot_n17_a6000": (289.27, 40.462), "ulap_ensemble_jetson_orin_nano": (20.72, 0.1221),
    "ulap_single_jetson_orin_nano": (19.73, 0.1140), "vla_jepa_a6000": (212.195, 27.3115),
    "ulap_a6000": (17.043, 1.6741), "act_a6000": (24.503, 2.7668), "sp_vla_a6000": (0.176, 0.00402),
    "sp_vla_a6000_high": (0.177, 0.00417),
}


def load_profile(name):
    _, profiles = load_cost_table()
    if name not in profiles:
        raise CostTableError(f"no profile '{name}'")
    return profiles[name]


def mean_per_success(total, successes):
    if successes < 1:
        raise CostTableError("mean per success: need at least one success")
    return total / successes


def test_device_table_matches_the_paper():
    devices, profiles = load_cost_table()
    for name, (ms, j) in PAPER.items():
        d = devices[name]
        assert d.time_s == pytest.approx(ms / 1000, rel=1e-12) and d.energy_j == j and d.source
    assert devices["sp_vla_a6000"].per == "action" and devices["pi05_a6000"].energy_j is None
    p = profiles["paper_groot_a6000_jetson"]
    assert (p.vla.name, p.local.name, p.local_ensemble.name) == \
        ("groot_n17_a6000", "ulap_single_jetson_orin_nano", "ulap_ensemble_jetson_orin_nano")
    assert (devices["ulap_single_jetson_orin_nano"].members, devices["ulap_ensemble_jetson_orin_nano"].members) == (1, 2)
    assert profiles["paper_jepa_a6000_ulap"].local_ensemble is None   # App. B prints no A6000 ensemble figure
    assert all(pr.source for pr in profiles.values())


def test_real_robot_counts_and_reductions():
    """App. B l.1464-1465: 1088/63 = 17.27, 359/70 = 5.13 -> 70.3 %; 1368/72, 390/73 -> 71.9 %."""
    g, u = mean_per_success(1088, 63), mean_per_success(359, 70)
    assert (round(g, 2), round(u, 2)) == (17.27, 5.13)
    assert round(100 * reduction(u, g), 1) == 70.3
    assert round(100 * reduction(mean_per_success(390, 73), mean_per_success(1368, 72)), 1) == 71.9
    with pytest.raises(CostTableError):
        mean_per_success(10, 0)


MEMBERS = {"vla_only": 0, "latency_vla_only": 0, "longer_chunk": 0, "single": 1, "risk": 1, "ensemble": 2,
           "risk_ensemble": 2, "latency_ulap": 2, "sp_vla": 0, "rt_cache": 0}


def _rows(condition, family, successes, vla_total, local_total, failures=3, rho="", delay=0, risk_total=0,
          members=None):
    """Successful rows whose counts sum to the given totals, plus failures and an infra failure to ignore."""
    m = str(MEMBERS[family] if members is None else members)
    split = lambda total, i: total // successes + (1 if i < total % successes else 0)
    rows = []
    for i in range(successes):
        rows.append(dict(condition=condition, family=family, rho=rho, delay_steps=str(delay), success="1",
                         vla_calls=str(split(vla_total, i)), local_calls=str(split(local_total, i)), infra_failure="0",
                         members=m, risk_evals=str(split(risk_total, i))))
    for i in range(failures):
        rows.append(dict(condition=condition, family=family, rho=rho, delay_steps=str(delay), success="0",
                         vla_calls="999", local_calls="999", infra_failure="0", members=m, risk_evals="999"))
    rows.append(dict(condition=condition, family=family, rho=rho, delay_steps=str(delay), success="1",
                     vla_calls="5000", local_calls="0", infra_failure="1", members=m, risk_evals="0"))
    return rows


def test_cost_rows_reproduce_the_real_robot_estimate():
    """Ping-pong with 963 local calls over 70 successes (13.76 per success, within the rho = 0.75
    schedule bound) gives the paper's 64.6 % time and 70.1 % energy reductions (§4.4 l.756-759)."""
    prof = load_profile("paper_groot_a6000_jetson")
    rows = _rows("vla_only", "vla_only", 63, 1088, 0) + _rows("ensemble_rho0.75", "ensemble", 70, 359, 963, rho="0.75")
    out = {r["condition"]: r for r in cost_rows(rows, prof)}
    assert list(out["vla_only"]) == COSTS_COLUMNS
    b, e = out["vla_only"], out["ensemble_rho0.75"]
    assert (b["successes"], e["successes"]) == (63, 70)
    assert round(b["vla_calls_per_success"], 2) == 17.27 and round(e["vla_calls_per_success"], 2) == 5.13
    assert b["time_per_success_s"] == pytest.approx(1088 / 63 * 0.28927)
    assert b["energy_per_success_j"] == pytest.approx(1088 / 63 * 40.462)
    assert b["time_reduction"] == pytest.approx(0.0)
    assert round(100 * e["time_reduction"], 1) == 64.6 and round(100 * e["energy_reduction"], 1) == 70.1
    assert e["profile"] == "paper_groot_a6000_jetson" and e["rho"] == "0.75"


def test_mean_of_episode_costs_equals_cost_of_mean_counts():
    prof = load_profile("paper_jepa_a6000_ulap")
    rows = [dict(condition="c", family="single", success="1", vla_calls=str(v), local_calls=str(l), members="1",
                 risk_evals="0") for v, l in [(3, 9), (5, 1), (4, 20)]]
    c = condition_costs(rows, prof)["c"]
    per_episode = [episode_cost(v, l, prof)[0] for v, l in [(3, 9), (5, 1), (4, 20)]]
    assert c["time_per_success_s"] == pytest.approx(sum(per_episode) / 3)


def test_unknown_energy_and_missing_baseline_are_empty():
    dev_v = DeviceCost("v", 0.1, None)
    prof = CostProfile("this_machine", dev_v, DeviceCost("l", 0.01, 0.5))
    rows = _rows("single_rho0.5", "single", 4, 8, 8)
    [row] = cost_rows(rows, prof)
    assert row["energy_per_success_j"] == "" and row["time_reduction"] == "" and row["energy_reduction"] == ""
    assert row["time_per_success_s"] == pytest.approx(2 * 0.1 + 2 * 0.01)


def test_latency_family_uses_latency_baseline_with_same_delay():
    prof = load_profile("paper_groot_a6000_jetson")
    rows = (_rows("vla_only", "vla_only", 2, 20, 0) + _rows("latency_vla_only_d3", "latency_vla_only", 2, 10, 0, delay=3)
            + _rows("latency_ulap_d3", "latency_ulap", 2, 5, 5, delay=3))
    out = {r["condition"]: r for r in cost_rows(rows, prof)}
    expect = 1 - (2.5 * 0.28927 + 2.5 * 0.02072) / (5 * 0.28927)
    assert out["latency_ulap_d3"]["time_reduction"] == pytest.approx(expect)


def test_bad_rows_name_the_row():
    prof = load_profile("paper_groot_a6000_jetson")
    with pytest.raises(CostTableError, match=r"episode row 1: column 'vla_calls' = 'x'"):
        condition_costs([dict(condition="a", success="1", vla_calls="1", local_calls="0", members="0", risk_evals="0"),
                         dict(condition="a", success="1", vla_calls="x", local_calls="0", members="0",
                              risk_evals="0")], prof)
    with pytest.raises(CostTableError, match="missing column 'local_calls'"):
        condition_costs([dict(condition="a", success="1", vla_calls="1", members="0", risk_evals="0")], prof)
    with pytest.raises(CostTableError, match="episode row 0: missing column 'members'"):
        condition_costs([dict(condition="a", success="1", vla_calls="1", local_calls="0", risk_evals="0")], prof)
    with pytest.raises(CostTableError, match="episode row 0: missing column 'risk_evals'"):
        condition_costs([dict(condition="a", success="1", vla_calls="1", local_calls="0", members="1")], prof)


def test_bad_tables_are_one_line_errors(tmp_path):
    good = DEFAULT_TABLE.read_text()
    cases = {
        "missing_device": (good.replace('local = "ulap_single_jetson_orin_nano"', 'local = "ulap_jetson_nano"', 1),
                           "profile 'paper_groot_a6000_jetson' key 'local': unknown device 'ulap_jetson_nano'"),
        "ensemble_is_single": (good.replace('local_ensemble = "ulap_ensemble_jetson_orin_nano"',
                                            'local_ensemble = "ulap_single_jetson_orin_nano"', 1),
                               "profile 'paper_groot_a6000_jetson' key 'local_ensemble': device "
                               "'ulap_single_jetson_orin_nano' runs 1 member(s), expected an ensemble (members >= 2)"),
        "single_is_ensemble": (good.replace('local = "ulap_single_jetson_orin_nano"',
                                            'local = "ulap_ensemble_jetson_orin_nano"', 1),
                               "profile 'paper_groot_a6000_jetson' key 'local': device "
                               "'ulap_ensemble_jetson_orin_nano' runs 2 members, expected the single predictor"),
        "bad_members": (good.replace("members = 2", "members = 0", 1), "key 'members'"),
        "no_time": (good.replace("time_ms = 289.27\n", "", 1), "device 'groot_n17_a6000': missing key 'time_ms'"),
        "bad_energy": (good.replace("energy_j = 40.462", "energy_j = -1", 1), "key 'energy_j'"),
        "typo": (good.replace("energy_j = 40.462", "energy = 40.462", 1), "unknown key 'energy'"),
        "malformed": ("[device.x\n", "malformed TOML"),
    }
    for name, (text, what) in cases.items():
        path = tmp_path / f"{name}.toml"
        path.write_text(text)
        with pytest.raises(CostTableError) as exc:
            load_cost_table(path)
        msg = str(exc.value)
        assert msg.startswith(str(path)) and what in msg and "\n" not in msg, (name, msg)
    with pytest.raises(CostTableError, match="no profile 'nope'"):
        load_profile("nope")


def test_profile_latency_with_a_fake_clock():
    calls = []
    ticks = iter(range(0, 10_000))
    clock = lambda: next(ticks) * 0.001  # each timed call spans exactly one 1 ms tick
    res = profile_latency(lambda: calls.append(1), warmup=5, blocks=3, calls_per_block=4, clock=clock)
    assert len(calls) == 5 + 12 and res["n"] == 12
    assert res["mean"] == pytest.approx(0.001) and res["p50"] == pytest.approx(0.001)
    assert res["p90"] == pytest.approx(0.001) and len(res["block_means"]) == 3
    real = profile_latency(lambda: sum(range(100)), warmup=2, blocks=2, calls_per_block=5)
    assert 0 < real["p50"] <= real["p90"] and real["n"] == 10
    with pytest.raises(ValueError, match="blocks"):
        profile_latency(lambda: None, warmup=0, blocks=0, calls_per_block=1)


def _by_condition(rows):
    return {r["condition"]: r for r in rows}


def test_each_family_is_priced_with_its_own_local_path():
    """Table tab:jetson-single-ensemble: single rows use the single predictor's 19.73 ms / 0.1140 J,
    ensemble rows the two-member 20.72 ms / 0.1221 J, in one profile (App. B cost model)."""
    prof = load_profile("paper_groot_a6000_jetson")
    rows = (_rows("vla_only", "vla_only", 2, 40, 0) + _rows("single_rho0.5", "single", 2, 20, 20, rho="0.5")
            + _rows("ensemble_rho0.5", "ensemble", 2, 20, 20, rho="0.5"))
    out = _by_condition(cost_rows(rows, prof))
    s, e = out["single_rho0.5"], out["ensemble_rho0.5"]
    assert s["time_per_success_s"] == pytest.approx(10 * 0.28927 + 10 * 0.01973)
    assert s["energy_per_success_j"] == pytest.approx(10 * 40.462 + 10 * 0.1140)
    assert e["time_per_success_s"] == pytest.approx(10 * 0.28927 + 10 * 0.02072)
    assert e["energy_per_success_j"] == pytest.approx(10 * 40.462 + 10 * 0.1221)
    assert (s["local_device"], e["local_device"]) == ("ulap_single_jetson_orin_nano", "ulap_ensemble_jetson_orin_nano")
    assert out["vla_only"]["local_device"] == ""   # no local-path invocations to price


def test_a_profile_without_an_ensemble_figure_leaves_ensemble_rows_unpriced():
    """App. B prints one A6000 ULAP figure (17.043 ms / 1.6741 J, the single predictor of the comparison):
    ensemble rows are not priced with it."""
    prof = load_profile("paper_jepa_a6000_ulap")
    rows = (_rows("vla_only", "vla_only", 2, 40, 0) + _rows("single_rho0.5", "single", 2, 20, 20, rho="0.5")
            + _rows("ensemble_rho0.5", "ensemble", 2, 20, 20, rho="0.5"))
    out = _by_condition(cost_rows(rows, prof))
    assert sorted(out) == ["single_rho0.5", "vla_only"]
    assert out["single_rho0.5"]["time_per_success_s"] == pytest.approx(10 * 0.212195 + 10 * 0.017043)
    assert unpriced_conditions(rows, prof) == ["ensemble_rho0.5"]
    assert unpriced_conditions(rows, load_profile("paper_groot_a6000_jetson")) == []
    three = _rows("ensemble_rho0.5", "ensemble", 2, 20, 20, rho="0.5", members=3)   # a 2-member figure, 3 members
    assert unpriced_conditions(three, load_profile("paper_groot_a6000_jetson")) == ["ensemble_rho0.5"]


def test_risk_evaluations_are_priced_as_local_calls():
    """App. D: the credit scheduler runs ULAP at VLA decisions too; each such pass costs one local call
    (time and energy) on top of N_V t_V + N_L t_L."""
    prof = load_profile("paper_groot_a6000_jetson")
    rows = _rows("vla_only", "vla_only", 2, 40, 0) + _rows("risk_rho0.5", "risk", 2, 20, 20, rho="0.5", risk_total=18)
    r = _by_condition(cost_rows(rows, prof))["risk_rho0.5"]
    assert r["risk_evals_per_success"] == 9 and r["local_device"] == "ulap_single_jetson_orin_nano"
    assert r["time_per_success_s"] == pytest.approx(10 * 0.28927 + (10 + 9) * 0.01973)
    assert r["energy_per_success_j"] == pytest.approx(10 * 40.462 + (10 + 9) * 0.1140)
    t, e = episode_cost(10, 10, prof, members=1, risk_evals=9)
    assert (t, e) == (pytest.approx(r["time_per_success_s"]), pytest.approx(r["energy_per_success_j"]))


def test_this_machine_prices_single_and_ensemble_rows_with_their_own_measurement():
    measured = {"vla": {"mean": 0.1}, "ulap_1": {"mean": 0.01}, "ulap_2": {"mean": 0.025}}
    prof = measured_profile(measured, 2)
    rows = (_rows("vla_only", "vla_only", 2, 40, 0) + _rows("single_rho0.5", "single", 2, 20, 20, rho="0.5")
            + _rows("ensemble_rho0.5", "ensemble", 2, 20, 20, rho="0.5")
            + _rows("risk_rho0.5", "risk", 2, 20, 20, rho="0.5", risk_total=4))
    out = _by_condition(cost_rows(rows, prof))
    assert out["single_rho0.5"]["time_per_success_s"] == pytest.approx(10 * 0.1 + 10 * 0.01)
    assert out["ensemble_rho0.5"]["time_per_success_s"] == pytest.approx(10 * 0.1 + 10 * 0.025)
    assert out["risk_rho0.5"]["time_per_success_s"] == pytest.approx(10 * 0.1 + 12 * 0.01)
    assert out["ensemble_rho0.5"]["local_device"] == "ulap_2_this_machine" and prof.local.members == 1
    assert measured_profile({"vla": {"mean": 0.1}, "ulap_1": {"mean": 0.01}}, 1).local_ensemble is None
    with pytest.raises(CostTableError, match="measured.json: missing 'ulap_2'"):
        measured_profile({"vla": {"mean": 0.1}, "ulap_1": {"mean": 0.01}}, 2)
