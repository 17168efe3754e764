"""manifests/latency.toml carries the paper's latency settings (§4.5, App. "LIBERO-Safety x pi0.5"), its
predictor is the paper's 1,862,151-parameter layout, and inconsistent latency settings fail in one line."""
from pathlib import Path

import pytest

from pipeline.manifest import load_manifest
from stages.config import ManifestSchema
from ulap.predictor.model import PRESETS, ULAP, ULAPConfig, count_parameters

REPO = Path(__file__).resolve().parents[2]


def _latency():
    return load_manifest("latency", REPO / "manifests", ManifestSchema).data


def test_latency_manifest_has_the_papers_settings():
    m = _latency()
    lat = m["evaluate"]["latency"]
    assert m["benchmark"]["chunk_length"] == 10                   # "The VLA generates ten actions"
    assert lat["exec_horizon"] == 5 and m["benchmark"]["exec_horizon"] == {lat["task"]: 5}  # "both paths execute five"
    assert lat["delay_steps"] == 3 and lat["rho"] == "0.5"        # three VLA delay steps, fixed 50 % schedule
    assert m["train"]["horizon"] == 5                             # five from the five previously executed
    assert lat["episodes"] >= 100 and m["evaluate"]["tasks"] == []


def test_latency_predictor_is_the_papers_count():
    """The config the train job builds for this manifest (robosuite: Da 7, Dp 8, two current views)."""
    m = _latency()
    config = ULAPConfig(horizon=m["train"]["horizon"], action_dim=7, proprio_dim=8, num_views=2,
                        grid=m["encode"]["grid"], num_tasks=len(m["benchmark"]["tasks"]))
    assert count_parameters(ULAP(config)) == PRESETS["libero-safety"].paper_params == 1_862_151


BASE = """
[experiment]
name = "t"
[benchmark]
tasks = ["lift_moving"]
chunk_length = 10
[train]
horizon = 5
[evaluate]
tasks = []
latency = { task = "lift_moving", delay_steps = 3, exec_horizon = 5, rho = "0.5", episodes = 4 }
"""


def _load(tmp_path, text):
    (tmp_path / "m.toml").write_text(text)
    return load_manifest("m", tmp_path, ManifestSchema).data


def test_base_is_valid(tmp_path):
    assert _load(tmp_path, BASE)["evaluate"]["latency"]["exec_horizon"] == 5


@pytest.mark.parametrize("edit,needle", [
    (("[train]\nhorizon = 5", "[train]\nhorizon = 6"), "evaluate.latency.exec_horizon: expected the predictor horizon 6"),
    (("chunk_length = 10", "chunk_length = 7"), "delay_steps + exec_horizon <= benchmark.chunk_length (7"),
    (("delay_steps = 3", "delay_steps = 5"), "expected delay_steps < exec_horizon"),
    (("tasks = []", 'tasks = ["lift_moving"]'), "train.horizon: 5 differs from benchmark.chunk_length (10)"),
    (('latency = { task = "lift_moving", delay_steps = 3, exec_horizon = 5, rho = "0.5", episodes = 4 }',
      "latency = false"), "train.horizon: 5 differs from benchmark.chunk_length (10)"),   # empty tasks: every task
    (("[train]\nhorizon = 5\n", ""), "evaluate.latency.exec_horizon: expected the predictor horizon 10"),
])
def test_inconsistent_latency_settings(tmp_path, edit, needle):
    from pipeline.errors import PipelineError

    text = BASE.replace(*edit)
    assert text != BASE
    with pytest.raises((PipelineError, ValueError)) as err:
        _load(tmp_path, text)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg.strip(), msg


def _row(cond, family, n, ok, red="", p=""):
    return {"condition": cond, "family": family, "task": "ALL", "episodes": n, "successes": ok,
            "success_rate": ok / n, "call_reduction": red, "mcnemar_p": p}


@pytest.mark.parametrize("ok,p,verdict", [(70, 0.001, "a significant gain, in the paper's direction"),
                                          (55, 0.4, "not significant at 0.05 with 100 paired episodes"),
                                          (45, 0.5, "no gain: the paper's result is not reproduced here")])
def test_report_prints_paper_beside_ours_with_a_plain_verdict(ok, p, verdict):
    from ulap.report.sections import _latency_vs_paper

    lat = [_row("latency_vla_only_k3", "latency_vla_only", 100, 50, 0.0),
           _row("latency_ulap_rho0.5_k3", "latency_ulap", 100, ok, 0.512, p)]
    out = _latency_vs_paper(lat)
    paper = [r for r in out["rows"] if r["source"] == "paper"]
    assert [round(r["gain_pp"], 1) for r in paper] == [11.0, 15.5] and [r["call_reduction"] for r in paper] == [0.518, 0.525]
    (ours,) = [r for r in out["rows"] if r["source"] == "ours"]
    assert ours["gain_pp"] == pytest.approx(ok - 50) and ours["call_reduction"] == 0.512 and ours["mcnemar_p"] == p
    assert verdict in out["text"] and f"{ok - 50:+.1f} pp" in out["text"] and "51.2 %" in out["text"]
    assert "(paper: +11.0 and +15.5 pp)" in out["text"] and "(paper: 51.8 % and 52.5 %)" in out["text"]


def test_latency_rows_pair_on_the_exact_delay_and_survive_a_missing_p_value():
    """k3 pairs with k3 only (a suffix match would pair k3 with k13), and an empty mcnemar_p reads as None."""
    from ulap.report.sections import _latency_vs_paper

    lat = [_row("latency_vla_only_k13", "latency_vla_only", 100, 10, 0.0),
           _row("latency_vla_only_k3", "latency_vla_only", 100, 50, 0.0),
           _row("latency_ulap_rho0.5_k3", "latency_ulap", 100, 60, 0.5, None)]
    out = _latency_vs_paper(lat)
    (ours,) = [r for r in out["rows"] if r["source"] == "ours"]
    assert ours["vla_only"] == 0.5 and "exact McNemar p = n/a" in out["text"] and "not established here" in out["text"]
