"""The report's opening screen across benchmark chains: selection rule, main table, real-robot table,
findings, and the verification that recomputes every printed number from episode rows."""
from ulap.report.overview import (
    NOT_REPRODUCED,
    NOT_TESTABLE,
    REPRODUCED,
    Chain,
    chain_label,
    findings,
    main_rows,
    opening_sections,
    real_robot_rows,
    select,
    condition_stats,
    verify_overview,
)
from ulap.report.render import render_report


def episodes(spec, task="t"):
    """spec: {condition: (family, rho, [(success, vla_calls), ...])}"""
    out = []
    for cond, (fam, rho, eps) in spec.items():
        for i, (s, v) in enumerate(eps):
            out.append({"task": task, "init_id": f"{task}/{i}", "condition": cond, "family": fam, "rho": rho,
                        "success": s, "vla_calls": v, "delay_steps": None})
    return out


SPEC = {
    "vla_only": ("vla_only", None, [(1, 10)] * 19 + [(0, 10)]),                # 95 %, 200 calls
    "single_rho0.5": ("single", "0.5", [(1, 5)] * 19 + [(0, 5)]),            # 95 % at 50 %
    "single_rho0.8": ("single", "0.8", [(1, 2)] * 17 + [(0, 2)] * 3),        # 85 %: below 95 % retention
    "ensemble_rho0.5": ("ensemble", "0.5", [(1, 5)] * 20),
    "ensemble_rho0.8": ("ensemble", "0.8", [(1, 2)] * 19 + [(0, 2)]),        # 95 % at 80 %
}


def chain(name="", bench=None, spec=SPEC, **kw):
    bench = bench or {"name": "robosuite", "suite": "", "eval_placement": "id", "policy": "teacher",
                      "suite_of": {"t": "static"}}
    return Chain(name=name, label=chain_label(name, bench), bench=bench, episodes=episodes(spec), **kw)


def test_selection_is_the_largest_reduction_at_95_percent_retention():
    st = condition_stats(chain().episodes)
    assert select(st, "single") == "single_rho0.5"
    assert select(st, "ensemble") == "ensemble_rho0.8"
    worse = dict(SPEC, **{"single_rho0.5": ("single", "0.5", [(0, 5)] * 20)})
    assert select(condition_stats(chain(spec=worse).episodes), "single") is None


def test_a_full_tie_selects_what_the_baselines_table_selects():
    from ulap.report.baselines_table import best_ulap
    tie = dict(SPEC, **{"single_rho0.6": ("single", "0.6", [(1, 5)] * 19 + [(0, 5)])})   # = single_rho0.5
    st = condition_stats(chain(spec=tie).episodes)
    summary = [{"condition": c, "family": s["family"], "retention": s["retention"], "success_rate": s["success_rate"],
                "call_reduction": s["call_reduction"]} for c, s in st.items()]
    (picked, _), = [b for b in best_ulap(summary) if b[0]["family"] == "single"]
    assert select(st, "single") == picked["condition"] == "single_rho0.5"


def test_main_rows_and_verification_fail_on_a_changed_number(tmp_path):
    ch = chain()
    row = main_rows([ch])[0]
    assert row["vla_only_success"] == 0.95 and row["single_call_reduction"] == 0.5
    assert row["ensemble_call_reduction"] == 0.8 and row["ensemble_retention"] == 1.0
    render_report("t", opening_sections([ch], {}, None, ["k"]), tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert verify_overview(md, [ch]) == []
    bad = md.replace("| 80.0% |", "| 79.9% |", 1)
    assert bad != md and any("call_reduction printed 79.9%" in p for p in verify_overview(bad, [ch]))
    # a selection that is not the largest reduction at >= 95 % is caught as well
    sel = md.replace("ensemble_rho0.8", "ensemble_rho0.5", 1)
    assert any("ensemble_condition" in p for p in verify_overview(sel, [ch]))


def test_a_latency_only_chain_has_no_main_row_and_verifies(tmp_path):
    """manifests/latency.toml has no VLA-only grid: its report has an empty main table, which is right, while a
    grid chain whose row is missing is caught."""
    lat = chain(spec={"latency_vla_only_k3": ("latency_vla_only", None, [(1, 10)] * 5),
                      "latency_ulap_rho0.5_k3": ("latency_ulap", "0.5", [(1, 5)] * 5)})
    assert main_rows([lat]) == []
    render_report("t", opening_sections([lat], {}, None, ["k"]), tmp_path)
    assert verify_overview((tmp_path / "report.md").read_text(), [lat]) == []
    grid = chain(name="b")
    assert any("has a VLA-only grid but no row" in p for p in verify_overview((tmp_path / "report.md").read_text(),
                                                                              [lat, grid]))


def test_real_robot_rows_follow_the_papers_formula():
    bench = {"name": "so101", "suite": "pick_place", "eval_placement": "ood", "policy": "teacher",
             "suite_of": {"t": "pick_place"}}
    spec = {"vla_only": ("vla_only", None, [(1, 16)] * 9 + [(0, 20)]),
            "single_rho0.75": ("single", "0.75", [(1, 5)] * 8 + [(0, 6)] * 2),
            "ensemble_rho0.75": ("ensemble", "0.75", [(1, 4)] * 9 + [(0, 6)]),
            "single_rho0.5": ("single", "0.5", [(1, 8)] * 10)}
    ch = chain("so101_ood", bench, spec, costs=[{"condition": "ensemble_rho0.75", "profile": "paper_groot_a6000_jetson",
                                                  "time_per_success_s": 1.5, "energy_per_success_j": 30.0}])
    rows = {r["condition"]: r for r in real_robot_rows([ch])}
    assert set(rows) == {"vla_only", "single_rho0.75", "ensemble_rho0.75"}
    assert rows["ensemble_rho0.75"]["R"] == 1 - 4 / 16 and rows["single_rho0.75"]["vla_calls_per_success"] == 5
    assert rows["ensemble_rho0.75"]["placement"] == "OOD" and rows["ensemble_rho0.75"]["time_per_success_s"] == 1.5
    # a teacher and a learned-base chain on the same placements: each printed row verifies against its own chain
    learned = chain("so101_learned", dict(bench, eval_placement="id", base=LEARNED["base"]),
                    dict(spec, vla_only=("vla_only", None, [(1, 16)] * 5 + [(0, 20)] * 5)))
    teacher = chain("so101", dict(bench, eval_placement="id"), spec)
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as d:
        render_report("t", opening_sections([teacher, learned], {}, None, ["k"]), Path(d))
        md = (Path(d) / "report.md").read_text()
    assert verify_overview(md, [teacher, learned]) == []
    # the bases table's training cost is recomputed from its examples and epochs
    samples = format(LEARNED["base"]["train_examples"] * LEARNED["base"]["epochs"], "d")
    assert f"| {samples} |" in md
    bad = verify_overview(md.replace(f"| {samples} |", "| 1234 |"), [teacher, learned])
    assert len(bad) == 1 and bad[0].startswith("table bases: ") and f"train_samples printed 1234, recomputed {samples}" in bad[0]
    assert {r["base_policy"] for r in real_robot_rows([teacher, learned])} == {"scripted teacher", "learned mlp (5.9 M)"}
    st = {f["benchmark"]: f for f in findings([ch]) if f["finding"].startswith("real-robot")}
    assert st["so101 (OOD, scripted teacher)"]["status"] == REPRODUCED      # 9/10 vs 9/10 kept


LEARNED = {"name": "robosuite", "suite": "", "eval_placement": "id", "policy": "learned", "suite_of": {"t": "static"},
           "chunk_length": 16, "base": {"architecture": "mlp", "parameters": 5_900_000, "chunk": 48, "demos_per_task": 50,
                    "epochs": 60, "selected_epoch": 26, "train_examples": 782, "val_l1": 0.36,
                    "demo_success_rate": {"static": 1.0}}}


def test_findings_mark_reproduced_not_reproduced_and_not_testable():
    longer = dict(SPEC, longer_32=("longer_chunk", None, [(1, 5)] * 6 + [(0, 5)] * 14))   # 30 % at 50 % fewer calls
    ch = chain(bench=LEARNED, spec=longer,
               compare=[{"task": "ALL", "family_a": "single", "family_b": "ensemble", "episodes": 20,
                         "successes_a": 19, "successes_b": 20, "holm_p": 1.0}])
    got = {f["finding"]: f for f in findings([ch])}
    assert got[">= 95 % retention with >= 45 % fewer VLA calls"]["status"] == REPRODUCED
    assert got["the ensemble adds success on average across fractions"]["status"] == REPRODUCED
    lc = got["local prediction beats longer open-loop chunks"]
    assert lc["status"] == REPRODUCED and "exact McNemar 13:0 of 20 pairs" in lc["ours"]   # 95 % vs 30 % at 50 %
    assert got["under VLA delay, VLA-ULAP raises success"]["status"] == NOT_TESTABLE
    flat = chain(bench=LEARNED, spec=dict(SPEC, longer_32=("longer_chunk", None, [(1, 5)] * 18 + [(0, 5)] * 2)))
    (f,) = [f for f in findings([flat]) if f["finding"] == "local prediction beats longer open-loop chunks"]
    assert f["status"] == NOT_REPRODUCED     # 95 % vs 90 %: not significant
    # a scripted teacher plans on an exact simulator copy: not testable, its H' numbers shown
    (t,) = [f for f in findings([chain(spec=longer)]) if f["finding"] == "local prediction beats longer open-loop chunks"]
    assert t["status"] == NOT_TESTABLE and "exact simulator copy" in t["ours"] and "longer_32" not in t["ours"]
    assert "32 30.0% at 50.0% fewer calls" in t["ours"]


def test_a_learned_base_below_half_is_reported_not_used_for_retention():
    weak = dict(SPEC, vla_only=("vla_only", None, [(1, 10)] * 8 + [(0, 10)] * 12))
    (f,) = [f for f in findings([chain(bench=LEARNED, spec=weak)]) if f["finding"].startswith(">= 95 %")]
    assert f["status"] == NOT_TESTABLE and "static (40.0%)" in f["ours"]
    from ulap.report.overview import base_rows
    (row,) = base_rows([chain(bench=LEARNED, spec=weak)])
    assert row["retention_claims"] == "not used: static below 50 %" and row["vla_only_by_suite"] == "static 8/20"
    assert row["base_policy"] == "learned mlp (5.9 M)"
    assert row["train_samples"] == 782 * 60          # examples x epochs: the training's deterministic cost
    assert chain_label("", LEARNED).endswith("learned base")


    # the dominance finding covers every prior method run, ACT included (paper §4.2: all three alternatives)
    act = dict(SPEC, **{"act_rho0.8": ("act", "0.8", [(1, 2)] * 20), "sp_vla_x8": ("sp_vla", None, [(1, 9)] * 18 + [(0, 9)] * 2)})
    (dom,) = [f for f in findings([chain(spec=act)]) if f["finding"].startswith("VLA-ULAP dominates")]
    assert dom["finding"] == "VLA-ULAP dominates every prior method run (act, sp_vla)"
    assert dom["status"] == NOT_REPRODUCED and dom["ours"] == "not dominated: act_rho0.8"   # 100 % at 80 %
