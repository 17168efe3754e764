"""Figure builders: files, valid specs, expected marks in the SVG, determinism, bad input.

All rows here are SYNTHETIC TEST DATA shaped like the stage outputs (csv strings), not results.
"""
import json
import re

import pytest

from ulap.report.figures import (
    build_baselines,
    build_costs,
    build_frontier,
    build_latency,
    build_longer_chunk,
    build_replay,
    render,
)
from ulap.report.figures.common import STAR, rho_label

RHOS = [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.75, 0.8, 1.0]
BASE = {"ALL": 0.93, "Lift": 0.99, "Stack": 0.90, "PickPlaceCan": 0.895}


def synthetic_summary():
    """SYNTHETIC summary.csv rows: VLA-only plus single/ensemble over nine local fractions."""
    rows = []
    for task, b in BASE.items():
        rows.append({"condition": "vla_only", "family": "vla_only", "rho": "", "members": "",
                     "task": task, "success_rate": str(b), "call_reduction": "0.0"})
        for fam, bonus in (("single", 0.0), ("ensemble", 0.012)):
            for r in RHOS:
                drop = 0.02 * r + 0.18 * max(0.0, r - 0.6) ** 1.5
                sr = min(1.0, max(0.0, b - drop + bonus * r))
                rows.append({"condition": f"{fam}_rho{r}", "family": fam, "rho": str(r),
                             "members": "2" if fam == "ensemble" else "1", "task": task,
                             "success_rate": f"{sr:.4f}", "call_reduction": f"{0.915 * r:.4f}"})
    for name, sr, cr in (("sp_vla_x1", 0.90, 0.35), ("sp_vla_x8", 0.86, 0.55)):
        rows.append({"condition": name, "family": "sp_vla", "rho": "", "task": "ALL",
                     "success_rate": str(sr), "call_reduction": str(cr)})
    for length, sr in ((4, 0.55), (6, 0.62), (16, 0.41)):
        rows.append({"condition": f"rt_cache_L{length}", "family": "rt_cache", "rho": "",
                     "task": "ALL", "success_rate": str(sr), "call_reduction": "1.0"})
    return rows


def synthetic_latency():
    """SYNTHETIC latency.csv rows (counts shaped like the paper's Table ulap-safety)."""
    out = []
    for task, (k0, k1) in (("moka_pots", (155, 177)), ("mug_microwave", (100, 131))):
        for cond, k in (("latency_vla_only", k0), ("latency_ulap_rho0.5", k1)):
            p = k / 200
            out.append({"task": task, "condition": cond, "delay_steps": "3", "episodes": "200",
                        "successes": str(k), "success_rate": str(p), "wilson_low": str(p - 0.06),
                        "wilson_high": str(p + 0.05), "mcnemar_p": ""})
    return out


def synthetic_costs(with_energy=True):
    """SYNTHETIC costs.csv rows for two profiles (energy empty where unknown)."""
    rows = []
    for prof, tv, tl, ev, el in (("paper_groot_a6000_jetson", 0.28927, 0.02072, 40.462, 0.1221),
                                 ("this_machine", 0.09, 0.012, None, None)):
        for cond, fam, rho, nv, nl in (("vla_only", "vla_only", "", 17.27, 0.0),
                                       ("ensemble_rho0.75", "ensemble", "0.75", 5.13, 12.6)):
            t, t0 = nv * tv + nl * tl, 17.27 * tv
            known = with_energy and ev is not None
            e = nv * ev + nl * el if known else None
            rows.append({"condition": cond, "family": fam, "rho": rho, "profile": prof,
                         "successes": "70", "vla_calls_per_success": str(nv),
                         "local_calls_per_success": str(nl), "time_per_success_s": str(t),
                         "energy_per_success_j": "" if e is None else str(e),
                         "time_reduction": str(1 - t / t0),
                         "energy_reduction": "" if e is None else str(1 - e / (17.27 * ev))})
    return rows


def synthetic_chunks():
    """SYNTHETIC longer_chunk.csv rows (shaped like the paper's SmolVLA H=20..50 study)."""
    return [{"condition": f"longer_chunk_H{h}", "exec_horizon": str(h), "episodes": "800",
             "successes": str(k), "success_rate": str(k / 800), "vla_calls": "1",
             "call_reduction": str(cr)}
            for h, k, cr in ((20, 519, 0.0), (30, 470, 0.31), (40, 440, 0.447), (50, 402, 0.534))]


def synthetic_replay():
    """SYNTHETIC replay rows: signal, fraction, rmse_reduction_pct."""
    return [{"signal": s, "fraction": str(f), "rmse_reduction_pct": f"{v + 10 * f:.2f}"}
            for f in (0.2, 0.5, 0.9)
            for s, v in (("image_change", 3), ("action_change", -2), ("embedding_risk", 6),
                         ("oracle", 25))]


def _names(paths):
    return sorted(p.name for p in paths)


def test_frontier_files_marks_and_bands(tmp_path):
    paths = build_frontier(synthetic_summary(), tmp_path)
    assert _names(paths) == sorted(["frontier.vl.json", "frontier.svg", "frontier.png",
                                    "frontier_tasks.vl.json", "frontier_tasks.svg",
                                    "frontier_tasks.png"])
    spec_text = (tmp_path / "frontier.vl.json").read_text()
    assert "://" not in spec_text                      # no remote URL anywhere in the spec
    spec = json.loads(spec_text)
    layers = {layer["name"]: layer for layer in spec["layer"]}
    green = layers["band_green"]["data"]["values"][0]
    amber = layers["band_amber"]["data"]["values"][0]
    # paper: green = >= 95 % retention up to the top, amber = 90-95 % of the VLA-only rate
    assert green["y"] == pytest.approx(0.95 * 93.0) and green["y2"] == spec["layer"][0][
        "encoding"]["y"]["scale"]["domain"][1]
    assert (amber["y"], amber["y2"]) == (pytest.approx(0.90 * 93.0), pytest.approx(0.95 * 93.0))
    assert layers["baseline_rule"]["mark"]["strokeDash"] == [6, 4]
    svg = (tmp_path / "frontier.svg").read_text()
    assert 'class="mark-rect role-mark band_green_marks"' in svg
    assert 'class="mark-rect role-mark band_amber_marks"' in svg
    rule = re.search(r'baseline_rule_marks"[^>]*>(<line[^>]*>)', svg).group(1)
    assert 'stroke-dasharray="6,4"' in rule
    star = re.search(r'baseline_star_marks"[^>]*>(.*?)</g>', svg).group(1)
    assert star.count("<path") == 1 and "L" in star    # one star, drawn as the custom path
    points = re.search(r'class="mark-symbol role-mark points_marks"[^>]*>(.*?)</g>', svg).group(1)
    assert points.count("<path") == 2 * len(RHOS)      # single + ensemble, overall panel
    assert 'fill="#F28C28"' in points and 'fill="#C2185B"' in points   # orange / raspberry
    for r in ("0.2", "0.75", "1.0"):
        assert f">{r}</text>" in svg                   # rho labels
    tasks_svg = (tmp_path / "frontier_tasks.svg").read_text()
    for k in range(3):                                  # Lift, PickPlaceCan, Stack panels
        assert f"p{k}_band_green_marks" in tasks_svg and f"p{k}_baseline_star_marks" in tasks_svg
    png = (tmp_path / "frontier.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and int.from_bytes(png[16:20], "big") > 800


def test_star_shape_is_five_pointed():
    assert STAR.startswith("M") and STAR.count("L") == 9 and STAR.endswith("Z")


def test_every_builder_is_byte_deterministic(tmp_path):
    def build_all(out):
        files = build_frontier(synthetic_summary(), out)
        files += build_baselines(synthetic_summary(), out)
        files += build_latency(synthetic_latency(), out)
        files += build_costs(synthetic_costs(), out)
        files += build_longer_chunk(synthetic_chunks(), out)
        files += build_replay(synthetic_replay(), out)
        return files
    first, second = build_all(tmp_path / "a"), build_all(tmp_path / "b")
    assert len(first) == 21 and all(p.stat().st_size > 0 for p in first)
    for a, b in zip(first, second):
        assert a.name == b.name and a.read_bytes() == b.read_bytes(), a.name  # json, svg, png
    for p in first:
        if p.suffix == ".json":
            json.loads(p.read_text())


def test_baselines_show_other_families(tmp_path):
    build_baselines(synthetic_summary(), tmp_path)
    svg = (tmp_path / "baselines.svg").read_text()
    assert ">SP-VLA</text>" in svg and ">RT-Cache</text>" in svg      # legend entries
    assert ">x8</text>" in svg and ">L6</text>" in svg                # variant labels


def test_latency_bars_have_wilson_whiskers_and_counts(tmp_path):
    build_latency(synthetic_latency(), tmp_path)
    svg = (tmp_path / "latency.svg").read_text()
    bars = re.search(r'role-mark bars_marks"[^>]*>(.*?)</g>', svg).group(1)
    whiskers = re.search(r'role-mark wilson_bars_marks"[^>]*>(.*?)</g>', svg).group(1)
    assert bars.count("<path") == 4 and whiskers.count("<line") == 4
    assert ">177/200</text>" in svg and ">gain +11.0 pp<" in svg and ">gain +15.5 pp<" in svg
    assert ">moka_pots<" in svg


def test_costs_panels_follow_known_metrics(tmp_path):
    build_costs(synthetic_costs(), tmp_path)
    spec = json.loads((tmp_path / "costs.vl.json").read_text())
    assert len(spec["concat"]) == 3                     # paper profile: time + energy; here: time
    svg = (tmp_path / "costs.svg").read_text()
    assert ">−65.1%</text>" in svg and ">−70.1%</text>" in svg   # time / energy reduction labels
    build_costs(synthetic_costs(with_energy=False), tmp_path)
    spec = json.loads((tmp_path / "costs.vl.json").read_text())
    assert len(spec["concat"]) == 2
    assert ">−70.1%</text>" not in (tmp_path / "costs.svg").read_text()


def test_longer_chunk_star_is_base_horizon(tmp_path):
    build_longer_chunk(synthetic_chunks(), tmp_path)
    spec = json.loads((tmp_path / "longer_chunk.vl.json").read_text())
    values = spec["data"]["values"]
    star = [v for v in values if v["family"] == "vla_only"]
    assert len(star) == 1 and star[0]["y"] == pytest.approx(100 * 519 / 800)
    assert sorted(v["label"] for v in values if v["family"] == "longer_chunk") == \
        ["H=30", "H=40", "H=50"]
    svg = (tmp_path / "longer_chunk.svg").read_text()
    assert "VLA only H=20 64.9%" in svg
    # with VLA-ULAP points, the star comes from the summary's vla_only row
    build_longer_chunk(synthetic_chunks(), tmp_path, ulap_rows=synthetic_summary(), name="lc2")
    values = json.loads((tmp_path / "lc2.vl.json").read_text())["data"]["values"]
    assert {v["family"] for v in values} == {"vla_only", "single", "ensemble", "longer_chunk"}


def test_replay_orders_signals_and_fractions(tmp_path):
    build_replay(synthetic_replay(), tmp_path)
    spec = json.loads((tmp_path / "replay.vl.json").read_text())
    colour = spec["layer"][0]["encoding"]["color"]["scale"]
    assert colour["domain"] == ["image_change", "action_change", "embedding_risk", "oracle"]
    assert spec["layer"][0]["encoding"]["x"]["sort"] == ["0.2", "0.5", "0.9"]


@pytest.mark.parametrize("rows, message", [
    ([], "summary: no rows"),
    ([{"condition": "vla_only", "family": "vla_only", "task": "ALL", "success_rate": "abc",
       "call_reduction": "0"}], "field 'success_rate' is 'abc'"),
    ([{"condition": "vla_only", "family": "vla_only", "task": "ALL", "success_rate": "1.5",
       "call_reduction": "0"}], "field 'success_rate' is '1.5', expected a value in [0.0, 1.0]"),
    ([{"condition": "single_rho0.5", "family": "single", "task": "ALL", "rho": "0.5",
       "success_rate": "0.9", "call_reduction": "0.4"}], "has no vla_only row"),
    ([{"condition": "x", "family": "single", "task": "ALL", "success_rate": "0.9"}],
     "has no field 'call_reduction'"),
    ("not rows", "summary: expected a list of row dicts"),
])
def test_frontier_bad_rows_give_one_line_errors(tmp_path, rows, message):
    with pytest.raises(ValueError) as info:
        build_frontier(rows, tmp_path)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_other_builders_name_table_and_field(tmp_path):
    bad = synthetic_latency()
    bad[0]["wilson_low"] = ""
    with pytest.raises(ValueError, match=r"^latency: row 0 field 'wilson_low' is empty"):
        build_latency(bad, tmp_path)
    bad = synthetic_costs()
    del bad[1]["time_per_success_s"]
    with pytest.raises(ValueError, match=r"^costs: row 1 has no field 'time_per_success_s'"):
        build_costs(bad, tmp_path)
    with pytest.raises(ValueError, match=r"^replay: no rows"):
        build_replay([], tmp_path)
    with pytest.raises(ValueError, match=r"^longer_chunk: row 0 field 'exec_horizon'"):
        build_longer_chunk([{"exec_horizon": "nan"}], tmp_path)


def test_renderer_refuses_remote_data():
    spec = {"data": {"url": "https://example.com/rows.csv"}, "mark": "point",
            "encoding": {"x": {"field": "a", "type": "quantitative"}}}
    with pytest.raises(ValueError, match="figure render failed.*not allowed"):
        render(spec)


def test_rho_labels_once_per_cluster(tmp_path):
    build_frontier(synthetic_summary(), tmp_path, per_task=False)
    values = json.loads((tmp_path / "frontier.vl.json").read_text())["data"]["values"]
    labelled = sorted(v["top_label"] for v in values if v["top_label"])
    assert labelled == sorted(rho_label(r) for r in RHOS)    # single+ensemble share one label
    # a point with the same rho far away on the plane keeps its own label
    rows = [{"condition": "vla_only", "family": "vla_only", "task": "ALL", "success_rate": "1",
             "call_reduction": "0"},
            {"condition": "single_rho0.5", "family": "single", "rho": "0.5", "task": "ALL",
             "success_rate": "1.0", "call_reduction": "0.47"},
            {"condition": "risk_rho0.5", "family": "risk", "rho": "0.5", "task": "ALL",
             "success_rate": "0.97", "call_reduction": "0.60"},
            {"condition": "single_rho1.0", "family": "single", "rho": "1.0", "task": "ALL",
             "success_rate": "0", "call_reduction": "0.95"}]
    build_frontier(rows, tmp_path, name="spread")
    values = json.loads((tmp_path / "spread.vl.json").read_text())["data"]["values"]
    assert {v["condition"]: v["top_label"] for v in values} == {
        "vla_only": "", "single_rho0.5": "0.5", "risk_rho0.5": "0.5", "single_rho1.0": "1.0"}
