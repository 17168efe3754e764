"""Bar figures: latency-aware pair, cost per successful episode, replay signals vs oracle.

Latency: paper §4.4 Table "ulap-safety" (VLA only vs VLA-ULAP under a modelled VLA delay).
Costs: paper §4.3 / Fig. "ulap-jetson-cost" and App. B "Successful-episode inference costs".
Replay: paper App. D Table "Offline action-RMSE reduction relative to fixed scheduling (%)".
"""
from __future__ import annotations

import re
from pathlib import Path

from .common import (
    FAMILY_STYLE,
    number,
    pct,
    require_rows,
    rho_label,
    style,
    text,
    top_spec,
    write_figure,
)

SIGNAL_COLOURS = {"image_change": "#4C78A8", "action_change": "#F58518",
                  "embedding_risk": "#54A24B", "oracle": "#333333"}
OTHER_COLOURS = ["#B279A2", "#9D755D", "#72B7B2", "#E45756", "#EECA3B"]
SHORT = {"single": "single", "ensemble": "ensemble", "risk": "risk", "risk_ensemble": "ensemble risk", "act": "ACT"}


def condition_label(family: str, condition: str, rho: float | None) -> str:
    """Short axis label, e.g. 'VLA only', 'single ρ=0.5', 'SP-VLA x8'."""
    if family in ("vla_only", "latency_vla_only"):
        return "VLA only"
    if family in SHORT and rho is not None:
        return f"{SHORT[family]} ρ={rho_label(rho)}"
    name, prefix = style(family)[0], family + "_"
    return f"{name} {condition[len(prefix):]}" if condition.startswith(prefix) else condition


def _latency_label(condition: str) -> str:
    if "vla_only" in condition:
        return "VLA only"
    m = re.search(r"rho([0-9.]+)", condition)
    return "VLA-ULAP" + (f" ρ={m.group(1)}" if m else "")


def build_latency(rows, out_dir, *, name: str = "latency", table: str = "latency") -> list[Path]:
    """Success with Wilson 95 % intervals per condition, grouped by task (if given) or delay."""
    rows = require_rows(rows, table)
    recs = []
    for i, row in enumerate(rows):
        cond = text(row, "condition", table, i)
        delay = number(row, "delay_steps", table, i, lo=0.0)
        n = number(row, "episodes", table, i, lo=1.0)
        k = number(row, "successes", table, i, lo=0.0, hi=n)
        sr = number(row, "success_rate", table, i, lo=0.0, hi=1.0)
        lo = number(row, "wilson_low", table, i, lo=0.0, hi=sr + 1e-9)
        hi = number(row, "wilson_high", table, i, lo=sr - 1e-9, hi=1.0)
        recs.append({"group": str(row.get("task") or "").strip(), "condition": cond, "label": _latency_label(cond),
                     "y": pct(sr), "lo": pct(lo), "hi": pct(hi), "count": f"{k:g}/{n:g}",
                     "delay": delay})
    several_delays = len({r["delay"] for r in recs}) > 1
    for r in recs:   # group by task (paper Table ulap-safety), and by delay where it varies
        delay = f"delay {r['delay']:g} steps"
        r["group"] = (f"{r['group']}|{delay}" if several_delays else r["group"]) if r["group"] \
            else delay
    gains = {}
    for g in sorted({r["group"] for r in recs}):
        members = [r for r in recs if r["group"] == g]
        base = [r for r in members if r["label"] == "VLA only"]
        if len(base) == 1 and len(members) == 2:   # paper: "Gain is the absolute increase in pp"
            other = next(r for r in members if r is not base[0])
            gains[g] = f"{g}|gain {other['y'] - base[0]['y']:+.1f} pp"   # '|': line break
    for r in recs:
        r["group_label"] = gains.get(r["group"], r["group"])
    recs.sort(key=lambda r: (r["group"], r["label"] != "VLA only", r["condition"]))
    labels = sorted({r["label"] for r in recs}, key=lambda s: (s != "VLA only", s))
    colours = ["#7F7F7F" if s == "VLA only" else style("single")[1] for s in labels]
    x = {"field": "group_label", "type": "nominal", "title": None, "sort": None,
         "axis": {"labelAngle": 0, "labelLimit": 260, "labelExpr": "split(datum.label, '|')"}}
    x_off = {"field": "label", "type": "nominal", "sort": labels}
    y = {"field": "y", "type": "quantitative", "title": "Success rate (%)",
         "scale": {"domain": [0, 100]}}
    delays = sorted({r["delay"] for r in recs})
    title = "Latency-aware execution" + (f" (VLA delay {delays[0]:g} steps)" if len(delays) == 1 else "")
    body = {"width": max(260, 170 * len(gains or {r['group'] for r in recs})), "height": 300,
            "data": {"values": recs}, "layer": [
                {"name": "bars", "mark": {"type": "bar", "width": {"band": 0.9}},
                 "encoding": {"x": x, "xOffset": x_off, "y": y,
                              "color": {"field": "label", "type": "nominal", "title": None,
                                        "scale": {"domain": labels, "range": colours}}}},
                {"name": "wilson_bars", "mark": {"type": "rule", "strokeWidth": 1.5, "color": "#222222"},
                 "encoding": {"x": x, "xOffset": x_off, "y": {**y, "field": "lo"},
                              "y2": {"field": "hi"}}},
                {"name": "wilson_caps", "mark": {"type": "tick", "thickness": 1.5, "size": 10,
                                                 "color": "#222222", "orient": "horizontal"},
                 "encoding": {"x": x, "xOffset": x_off, "y": {**y, "field": "hi"}}},
                {"name": "counts", "mark": {"type": "text", "dy": -8, "fontSize": 11},
                 "encoding": {"x": x, "xOffset": x_off, "y": {**y, "field": "hi"},
                              "text": {"field": "count"}}}]}
    spec = top_spec({"text": title, "subtitle": "bars: success rate; whiskers: Wilson 95% "
                     "interval; labels: successes/episodes"}, body,
                    description="VLA only vs VLA-ULAP under modelled VLA delay (paper §4.4)")
    return write_figure(spec, out_dir, name)


COST_METRICS = (("time_per_success_s", "time_reduction", "Inference time per successful episode (s)"),
                ("energy_per_success_j", "energy_reduction", "Inference energy per successful episode (J)"))


def build_costs(rows, out_dir, *, name: str = "costs", table: str = "costs") -> list[Path]:
    """One bar panel per (profile, metric) where the metric is known for some condition."""
    rows = require_rows(rows, table)
    recs = []
    for i, row in enumerate(rows):
        fam = text(row, "family", table, i)
        cond = text(row, "condition", table, i)
        rho = number(row, "rho", table, i, optional=True)
        rec = {"profile": text(row, "profile", table, i), "family": fam, "condition": cond,
               "family_label": style(fam)[0], "label": condition_label(fam, cond, rho),
               "order": (list(FAMILY_STYLE).index(fam) if fam in FAMILY_STYLE else 99,
                         -1.0 if rho is None else rho, cond)}
        for value_field, red_field, _t in COST_METRICS:
            optional = value_field == "energy_per_success_j"   # "empty if unknown" (costs.csv)
            rec[value_field] = number(row, value_field, table, i, optional=optional, lo=0.0)
            red = number(row, red_field, table, i, optional=True, hi=1.0)
            rec[red_field] = "" if red is None or fam == "vla_only" else f"−{pct(red):.1f}%" \
                if red >= 0 else f"+{-pct(red):.1f}%"
        recs.append(rec)
    recs.sort(key=lambda r: (r["profile"], r["order"]))
    for r in recs:
        del r["order"]
        same = [q for q in recs if q["profile"] == r["profile"] and q["label"] == r["label"]]
        if len(same) > 1:          # short labels must stay unique within a panel
            for q in same:
                q["label"] = q["condition"]
    fams = [f for f in FAMILY_STYLE if any(r["family"] == f for r in recs)]
    fams += sorted({r["family"] for r in recs} - set(fams))
    colour = {"field": "family_label", "type": "nominal", "title": None,
              "scale": {"domain": [style(f)[0] for f in fams], "range": [style(f)[1] for f in fams]}}
    panels = []
    for profile in sorted({r["profile"] for r in recs}):
        for value_field, red_field, title in COST_METRICS:
            vals = [r for r in recs if r["profile"] == profile and r[value_field] is not None]
            if not vals:
                continue
            x = {"field": "label", "type": "nominal", "title": None, "sort": None,
                 "axis": {"labelAngle": -40, "labelLimit": 160}}
            y = {"field": value_field, "type": "quantitative", "title": title.split(" per ")[0] +
                 (" (s)" if value_field.endswith("_s") else " (J)")}
            panels.append({"title": {"text": f"{title}", "subtitle": f"profile: {profile}"},
                           "width": max(220, 34 * len(vals)), "height": 220,
                           "data": {"values": vals}, "layer": [
                               {"mark": {"type": "bar"}, "encoding": {"x": x, "y": y, "color": colour}},
                               {"mark": {"type": "text", "dy": -6, "fontSize": 10},
                                "encoding": {"x": x, "y": y, "text": {"field": red_field}}}]})
    body = {"concat": panels, "columns": 2, "resolve": {"scale": {"y": "independent"}}}
    spec = top_spec({"text": "Cost per successful episode", "subtitle": "T = N_V t_V + N_L t_L, "
                     "E = N_V e_V + N_L e_L; labels: reduction vs VLA only"}, body,
                    description="paper App. B 'Successful-episode inference costs'")
    return write_figure(spec, out_dir, name)


def _fraction_key(label: str):
    try:
        return (0, float(label), label)
    except ValueError:
        return (1, 0.0, label)


def build_replay(rows, out_dir, *, name: str = "replay", table: str = "replay") -> list[Path]:
    """Offline action-RMSE reduction vs fixed scheduling (%), per signal and local fraction."""
    rows = require_rows(rows, table)
    recs = []
    for i, row in enumerate(rows):
        frac = text(row, "fraction", table, i)
        try:
            frac = rho_label(float(frac))
        except ValueError:
            pass          # e.g. 'mean'
        recs.append({"signal": text(row, "signal", table, i), "fraction": frac,
                     "value": round(number(row, "rmse_reduction_pct", table, i), 6)})
    signals = [s for s in SIGNAL_COLOURS if any(r["signal"] == s for r in recs)]
    signals += sorted({r["signal"] for r in recs} - set(signals))
    colours = [SIGNAL_COLOURS.get(s) or OTHER_COLOURS[k % len(OTHER_COLOURS)]
               for k, s in enumerate(signals)]
    fractions = sorted({r["fraction"] for r in recs}, key=_fraction_key)
    x = {"field": "fraction", "type": "nominal", "title": "Requested local fraction",
         "sort": fractions, "axis": {"labelAngle": 0}}
    body = {"width": max(320, 26 * len(recs)), "height": 260, "data": {"values": recs}, "layer": [
        {"mark": {"type": "bar"}, "encoding": {
            "x": x, "xOffset": {"field": "signal", "sort": signals},
            "y": {"field": "value", "type": "quantitative",
                  "title": "Action-RMSE reduction vs fixed (%)"},
            "color": {"field": "signal", "type": "nominal", "title": None,
                      "scale": {"domain": signals, "range": colours}}}},
        {"mark": {"type": "rule", "color": "#222222"}, "encoding": {"y": {"datum": 0}}}]}
    spec = top_spec({"text": "Offline replay: routing signals vs oracle bound",
                     "subtitle": "positive = lower action RMSE than fixed scheduling"}, body,
                    description="paper App. D offline comparison; oracle = MILP upper bound")
    return write_figure(spec, out_dir, name)
