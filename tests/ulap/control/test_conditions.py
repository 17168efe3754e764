"""Closed-loop condition grid (paper App. B "Metrics"; App. D closed-loop risk-aware scheduling)."""
import tomllib
from pathlib import Path

from ulap.control.conditions import hybrid_conditions

REPO = Path(__file__).resolve().parents[3]
EV = {"fractions": ["0.2", "0.5", "1.0"], "families": ["single", "ensemble"], "risk_aware": True}


def test_risk_aware_runs_on_the_single_predictor():
    """App. D: "Both schedulers use the same predictor": risk vs fixed on ONE predictor (members = 1)."""
    conds = hybrid_conditions(EV, 16, 2)
    risk = [c for c in conds if c.family == "risk"]
    assert [c.name for c in risk] == ["risk_rho0.2", "risk_rho0.5"]   # App. D: fractions 0.2-0.9 only
    assert all(c.kind == "credit" and c.members == 1 for c in risk), risk
    single = {c.rho: c for c in conds if c.family == "single"}
    assert all(single[c.rho].members == c.members and single[c.rho].exec_horizon == c.exec_horizon for c in risk)
    assert not [c for c in conds if c.family == "risk_ensemble"]


def test_risk_on_the_ensemble_is_its_own_family():
    conds = hybrid_conditions(dict(EV, risk_ensemble=True), 16, 2)
    ens = [c for c in conds if c.family == "risk_ensemble"]
    assert [c.name for c in ens] == ["risk_ensemble_rho0.2", "risk_ensemble_rho0.5"]
    assert all(c.kind == "credit" and c.members == 2 for c in ens)
    assert not [c for c in hybrid_conditions(dict(EV, risk_ensemble=True), 16, 1) if c.family == "risk_ensemble"]


def test_default_and_smoke_manifests_run_the_risk_aware_scheduler():
    """default runs it on the robosuite learned base (paper App. D), smoke on its base chain."""
    default = tomllib.loads((REPO / "manifests" / "default.toml").read_text())
    assert default["benchmarks"]["robosuite_learned"]["evaluate"].get("risk_aware") is True
    smoke = tomllib.loads((REPO / "manifests" / "smoke.toml").read_text())
    assert smoke["evaluate"].get("risk_aware") is True
