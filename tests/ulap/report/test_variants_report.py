"""The variants comparison (paper App. "Ablation studies"): paired frontier rows, exact McNemar + Holm
across fractions, the paper's findings and verdicts, the figure, and the recomputation check."""
from __future__ import annotations

import pytest

from ulap.analysis.stats import holm, mcnemar_exact
from ulap.report.render import render_report
from ulap.report.variants import cliffs, compare, finding, recompute_cliffs, sections, topic, verify, vla_only_identical


def episodes(successes: dict[str, list[int]], calls: dict[str, int], tasks=("lift", "stack")) -> list[dict]:
    """Rows of episodes.csv: per condition the success of each (task, init) pair in order."""
    rows = []
    for cond, succ in successes.items():
        family, _, rho = cond.partition("_rho")
        family = family or cond
        per_task = len(succ) // len(tasks)
        for i, s in enumerate(succ):
            v = calls[cond]
            rows.append({"task": tasks[i // per_task], "init_id": f"eval/{i % per_task}", "condition": cond,
                         "family": family, "rho": rho, "members": 1 if family == "single" else "",
                         "delay_steps": "", "exec_horizon": 16, "seed": i, "success": s, "steps": 100,
                         "vla_calls": v, "local_calls": 8 - v, "decisions": 8, "schedule": "V" * v + "L" * (8 - v),
                         "infra_failure": 0, "risk_evals": 0})
    return rows


N = 20
BASE = episodes({"vla_only": [1] * N, "single_rho0.5": [1] * 18 + [0] * 2, "single_rho1.0": [1] * 16 + [0] * 4},
                {"vla_only": 8, "single_rho0.5": 4, "single_rho1.0": 1})
WORSE = episodes({"vla_only": [1] * N, "single_rho0.5": [0] * 10 + [1] * 8 + [0] * 2,
                  "single_rho1.0": [0] * 14 + [1] * 2 + [0] * 4},
                 {"vla_only": 8, "single_rho0.5": 4, "single_rho1.0": 1})


def test_frontier_rows_are_paired_with_mcnemar_and_holm_across_fractions():
    rows = compare(BASE, WORSE, "no_state_mlp")
    assert [r["rho"] for r in rows] == ["0.5", "1.0"]
    r5, r1 = rows
    assert (r5["base_successes"], r5["variant_successes"], r5["base_wins"], r5["variant_wins"]) == (18, 8, 10, 0)
    assert r5["base_call_reduction"] == 0.5 and r1["variant_call_reduction"] == 0.875
    assert r5["mcnemar_p"] == mcnemar_exact(10, 0) and r1["mcnemar_p"] == mcnemar_exact(14, 0)
    assert [r["holm_p"] for r in rows] == holm([r5["mcnemar_p"], r1["mcnemar_p"]])
    assert vla_only_identical(BASE, WORSE)


def test_variants_must_keep_the_evaluation_initial_states():
    fewer = [r for r in WORSE if r["init_id"] != "eval/3"]
    with pytest.raises(ValueError, match="unpaired; a variant must keep the evaluation initial states"):
        compare(BASE, fewer, "v")


def test_findings_put_the_paper_beside_our_verdict():
    rows = compare(BASE, WORSE, "no_state_mlp")
    f = finding("no_state_mlp", {"train.model.state_mlp": False}, rows, {"encode.grid": 7})
    assert "lowers success at all but the smallest local fraction" in f["paper"]
    assert f["base_higher"] == 2 and f["significant"] == 2 and f["verdict"] == "agrees, significant at 2 fraction(s)"
    same = compare(BASE, BASE, "lite2")
    g = finding("lite2", {"encode.encoder": "efficientnet-lite2"}, same, {"encode.encoder": "efficientnet-lite0"})
    assert "all adjusted p > 0.71" in g["paper"] and g["verdict"] == "agrees: no significant difference"
    bad = finding("lite2", {"encode.encoder": "efficientnet-lite2"}, rows, {"encode.encoder": "efficientnet-lite0"})
    assert bad["verdict"].startswith("disagrees: significant at 2")
    e = finding("epochs_30", {"train.epochs": 30}, rows, {})
    assert e["verdict"] == "no paper counterpart" and "no such ablation" in e["paper"]
    h = finding("no_history", {"train.model.history": False}, rows, {})
    assert h["verdict"].startswith("partly agrees in direction (history helps at <= 50% reduction: yes")
    tie = finding("grid_1", {"encode.grid": 1}, compare(BASE, BASE, "grid_1"), {"encode.grid": 7})
    assert tie["verdict"] == "inconclusive: base higher at 0, variant higher at 0 of 2 fraction(s)"
    assert finding("h", {"train.model.history": False}, compare(BASE, BASE, "h"), {})["verdict"].startswith(
        "inconclusive in direction (history helps at <= 50% reduction: no direction")
    g14 = finding("grid_14", {"encode.grid": 14}, compare(WORSE, BASE, "grid_14"), {"encode.grid": 7})
    assert "than 14x14 at all nine settings" in g14["paper"] and g14["verdict"].startswith("disagrees: variant significantly")


def report(tmp_path, rows, findings, cliff=None):
    cliff = cliffs({"": BASE, "v": WORSE}, {}) if cliff is None else cliff
    render_report("t", sections("ablations", rows, findings, {"": "0" * 16, "v": "1" * 16}, {"v": True}, [], cliff),
                  tmp_path)
    return (tmp_path / "report.md").read_text()


def test_every_printed_number_is_recomputed_from_episodes(tmp_path):
    rows = compare(BASE, WORSE, "v")
    findings = [finding("v", {"train.model.state_mlp": False}, rows, {})]
    md = report(tmp_path, rows, findings)
    assert verify(md, {"": BASE, "v": WORSE}) == []
    tampered = md.replace("| 90.0% |", "| 91.0% |", 1)
    assert tampered != md
    assert any("base_success_rate printed 91.0%, recomputed 90.0%" in p for p in verify(tampered, {"": BASE, "v": WORSE}))
    wrong = [dict(r, holm_p=r["mcnemar_p"]) for r in rows]       # Holm forgotten: caught
    assert any("holm_p" in p for p in verify(report(tmp_path, wrong, findings), {"": BASE, "v": WORSE}))
    missing = report(tmp_path, rows[:1], findings)
    assert any("recomputed from episodes, not printed" in p for p in verify(missing, {"": BASE, "v": WORSE}))


def test_a_manifest_without_variants_reports_nothing_to_compare(tmp_path):
    render_report("t", sections("default", [], [], {"": "0" * 16}, {}, []), tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "declares no [variants.*]" in md and verify(md, {"": BASE}) == []


def test_the_cliff_is_the_first_fraction_below_95_percent_retention(tmp_path):
    steps = episodes({"vla_only": [1] * 19 + [0], "single_rho0.5": [1] * 19 + [0], "single_rho0.7": [1] * 18 + [0] * 2,
                      "single_rho0.8": [1] * 17 + [0] * 3, "single_rho1.0": [1] * 19 + [0]},
                     {"vla_only": 8, "single_rho0.5": 4, "single_rho0.7": 3, "single_rho0.8": 2, "single_rho1.0": 1})
    rows = {r["variant"]: r for r in cliffs({"": BASE, "epochs_30": steps}, {"epochs_30": {"train.epochs": 30}})}
    # base: 18/20 at 0.5 is 90 % of VLA-only's 20/20 -> falls off at once
    assert (rows["(base)"]["held_to"], rows["(base)"]["cliff_rho"], rows["(base)"]["cliff_retention"]) == ("none", "0.5", 0.9)
    # 18/20 over 19/20 = 94.7 % < 95 %: the cliff is at 0.7 although 1.0 recovers; held to 0.5 at 50 % fewer calls
    e = rows["epochs_30"]
    assert (e["held_to"], e["held_call_reduction"], e["cliff_rho"], e["cliff_success_rate"]) == ("0.5", 0.5, "0.7", 0.9)
    assert e["overrides"] == "train.epochs = 30" and e["fractions"] == 4 and e["vla_only_success_rate"] == 0.95
    steady = episodes({"vla_only": [1] * 20, "single_rho0.5": [1] * 19 + [0]}, {"vla_only": 8, "single_rho0.5": 4})
    held = cliffs({"": BASE, "v": steady}, {})[-1]
    assert (held["held_to"], held["cliff_rho"], held["cliff_success_rate"]) == ("0.5", "none", None)
    truth = recompute_cliffs({"": BASE, "epochs_30": steps})
    assert {k: v for k, v in rows["epochs_30"].items() if k in truth[("epochs_30", "single")]} == truth[("epochs_30", "single")]
    # printed and re-read: a tampered cliff is caught
    cl = cliffs({"": BASE, "v": WORSE}, {})
    md = report(tmp_path, compare(BASE, WORSE, "v"), [], cl)
    assert verify(md, {"": BASE, "v": WORSE}) == []
    bad = report(tmp_path, compare(BASE, WORSE, "v"), [], [dict(cl[0], cliff_rho="1.0")] + cl[1:])
    assert any("variants_cliff: (base)/single cliff_rho printed 1.0, recomputed 0.5" in p
               for p in verify(bad, {"": BASE, "v": WORSE}))


def test_without_variants_there_is_no_cliff_table_even_without_a_grid():
    latency_only = [dict(r, condition="latency_vla_only_k3", family="latency_vla_only") for r in BASE[:4]]
    assert cliffs({"": latency_only}, {}) == [] and cliffs({"": BASE}, {}) == []


def test_variants_fall_into_the_papers_ablation_topics():
    assert topic({"train.model.state_mlp": False}) == topic({"train.model.history": False}) == ("inputs", "Input ablations")
    assert topic({"encode.grid": 14})[0] == "token_grid" and topic({"encode.encoder": "efficientnet-lite2"})[0] == "backbone"
    assert topic({"train.epochs": 120, "train.warmup_epochs": 8})[0] == "budget"
    assert topic({"train.epochs": 30, "encode.grid": 1})[0] == topic({})[0] == "other"


@pytest.mark.slow
def test_a_topic_figure_has_one_panel_per_family_with_a_colour_per_variant(tmp_path):
    import json

    from ulap.report.figures.variants import build_variants

    rows = compare(BASE, WORSE, "a") + compare(BASE, BASE, "b")
    files = build_variants(rows, 1.0, tmp_path, title="Input ablations")
    assert sorted(p.suffix for p in files) == [".json", ".png", ".svg"]
    spec = json.loads((tmp_path / "variants_frontier.vl.json").read_text())
    assert spec["title"]["text"] == "Input ablations"
    assert [p["title"] for p in spec["concat"]] == ["a, b vs base (single)"]
    labels = [p["family_label"] for p in spec["concat"][0]["data"]["values"]]
    assert labels.count("base (single)") == 2 and labels.count("a (single)") == labels.count("b (single)") == 2
    scales = [e["color"]["scale"] for p in spec["concat"] for layer in p["layer"]
              for e in [layer.get("encoding", {})] if "color" in e]
    assert scales and all(s["domain"] == ["VLA only", "base (single)", "a (single)", "b (single)"] for s in scales)
    assert len(set(scales[0]["range"][2:])) == 2


@pytest.mark.slow
def test_one_figure_per_topic_and_none_for_a_topic_without_rows(tmp_path):
    from ulap.report.variants import topic_figures

    frontier = compare(BASE, WORSE, "no_state_mlp") + compare(BASE, BASE, "no_history") + compare(BASE, BASE, "epochs_30")
    overrides = {"no_state_mlp": {"train.model.state_mlp": False}, "no_history": {"train.model.history": False},
                 "epochs_30": {"train.epochs": 30}, "grid_14": {"encode.grid": 14}}     # grid_14: no rows
    keys = {"": "0" * 16, "no_state_mlp": "1" * 16, "no_history": "2" * 16, "epochs_30": "3" * 16, "grid_14": "4" * 16}
    figs = topic_figures(frontier, BASE, overrides, keys, tmp_path)
    assert [f["png"].rsplit("/", 1)[-1] for f in figs] == ["variants_inputs.png", "variants_budget.png"]
    assert figs[0]["caption"].startswith("Input ablations: no_state_mlp, no_history")
    assert figs[0]["source_keys"] == ["0" * 16, "1" * 16, "2" * 16] and (tmp_path / "variants_budget.svg").is_file()
