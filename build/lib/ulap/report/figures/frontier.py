"""Success rate vs VLA-call reduction (the paper's main figure type) and its variants.

Paper Fig. "ulap-fixed" / "ulap-fixed-suites": star + dashed line = VLA-only success rate,
green band = >= 95 % retention, amber band = 90-95 % retention, orange circles = single
predictor, raspberry squares = ensemble. App. "ulap-chunk-length": longer open-loop chunks
vs VLA-ULAP on the same plane. §4.2 / the prior-methods comparison figure: ACT, SP-VLA and RT-Cache as other families.
Input rows follow summary.csv / longer_chunk.csv (fractions in [0, 1]; csv strings accepted).
"""
from __future__ import annotations

import math
from pathlib import Path

from .common import (
    AMBER,
    FAMILY_STYLE,
    GREEN,
    number,
    pct,
    require_rows,
    rho_label,
    style,
    text,
    top_spec,
    write_figure,
)

FRONTIER_FAMILIES = ("vla_only", "single", "ensemble", "risk", "risk_ensemble")
BASELINE_PLOT_FAMILIES = ("vla_only", "single", "ensemble", "risk", "risk_ensemble", "act", "sp_vla", "rt_cache")
CONNECTED = ("single", "ensemble", "risk", "risk_ensemble", "act", "longer_chunk")  # families drawn as a line over rho/H
RETENTION_BANDS = ((0.95, GREEN, "≥95% retention"), (0.90, AMBER, "90–95%"))  # paper's bands


def _family_order(families) -> list[str]:
    known = [f for f in FAMILY_STYLE if f in families]
    return known + sorted(f for f in families if f not in FAMILY_STYLE)


def _axis_range(values, pad_frac: float, lo_clip: float, hi_clip: float, step: float = 5.0):
    """Domain covering values with padding, snapped outward to multiples of step."""
    lo, hi = min(values), max(values)
    pad = max(pad_frac * (hi - lo), 1.5)
    lo = max(lo_clip, math.floor((lo - pad) / step) * step)
    hi = min(hi_clip, math.ceil((hi + pad) / step) * step)
    return [lo, hi]


def _point_label(family: str, condition: str, rho: float | None) -> str:
    if rho is not None:
        return rho_label(rho)
    prefix = family + "_"
    return condition[len(prefix):] if condition.startswith(prefix) else ""


def frontier_panel(points: list[dict], baseline: float, title: str, families: list[str], *,
                   width: int, height: int, baseline_label: str = "VLA only",
                   connect: bool = True, prefix: str = "") -> dict:
    """One layered panel. points: dicts with x, y (percent), family, label, condition.

    prefix makes the layer names unique when several panels are concatenated."""
    b = baseline
    ys = [p["y"] for p in points] + [b, 0.90 * b]
    xs = [p["x"] for p in points] + [0.0]
    y_dom = _axis_range(ys, 0.08, 0.0, 100.0)
    x_dom = _axis_range(xs, 0.04, -100.0, 105.0)
    top = y_dom[1]
    labels = [style(f)[0] for f in families]
    x_enc = {"field": "x", "type": "quantitative", "title": "VLA-call reduction (%)",
             "scale": {"domain": x_dom, "nice": False, "zero": False},
             "axis": {"tickCount": 10 if width >= 400 else 5}}
    y_enc = {"field": "y", "type": "quantitative", "title": "Success rate (%)",
             "scale": {"domain": y_dom, "nice": False, "zero": False}}
    legend_scale = {"domain": labels}
    bands = [{"y": round(0.95 * b, 6), "y2": top, "name": RETENTION_BANDS[0][2]},
             {"y": round(0.90 * b, 6), "y2": round(0.95 * b, 6), "name": RETENTION_BANDS[1][2]}]
    layers = []
    for band, (_lo, colour, _n) in zip(bands, RETENTION_BANDS):  # green then amber
        layers.append({
            "name": prefix + ("band_green" if colour == GREEN else "band_amber"),
            "data": {"values": [band]},
            "mark": {"type": "rect", "color": colour, "opacity": 0.18},
            "encoding": {"y": {**y_enc, "field": "y"}, "y2": {"field": "y2"},
                         "x": {"value": 0}, "x2": {"value": "width"}}})
        layers.append({
            "name": prefix + ("band_label_green" if colour == GREEN else "band_label_amber"),
            "data": {"values": [band]},
            "mark": {"type": "text", "align": "left", "baseline": "bottom", "dx": 4, "dy": -2,
                     "fontSize": 10, "color": "#555555"},
            "encoding": {"y": {"field": "y", "type": "quantitative"}, "x": {"value": 0},
                         "text": {"field": "name"}}})
    layers.append({
        "name": prefix + "baseline_rule",
        "data": {"values": [{"y": b, "label": f"{baseline_label} {b:.1f}%"}]},
        "mark": {"type": "rule", "strokeDash": [6, 4], "color": "#222222", "strokeWidth": 1.3},
        "encoding": {"y": {"field": "y", "type": "quantitative"}}})
    for halo in (True, False):
        layers.append({
            "name": prefix + ("baseline_label_halo" if halo else "baseline_label"),
            "data": {"values": [{"y": b, "label": f"{baseline_label} {b:.1f}%"}]},
            "mark": {"type": "text", "align": "right", "baseline": "bottom", "dx": -4, "dy": -3,
                     "fontSize": 11, "color": "#222222",
                     **({"stroke": "white", "strokeWidth": 3, "strokeJoin": "round"} if halo else {})},
            "encoding": {"y": {"field": "y", "type": "quantitative"}, "x": {"value": "width"},
                         "text": {"field": "label"}}})
    colour = {"field": "family_label", "type": "nominal", "title": None,
              "scale": {**legend_scale, "range": [style(f)[1] for f in families]}}
    shape = {"field": "family_label", "type": "nominal", "title": None,
             "scale": {**legend_scale, "range": [style(f)[2] for f in families]}}
    if connect:
        layers.append({
            "name": prefix + "family_lines",
            "transform": [{"filter": {"field": "family", "oneOf": list(CONNECTED)}}],
            "mark": {"type": "line", "strokeWidth": 1.2, "opacity": 0.55},
            "encoding": {"x": x_enc, "y": y_enc, "order": {"field": "x", "type": "quantitative"},
                         "color": colour, "detail": {"field": "family_label"}}})
    tooltip = [{"field": "condition"}, {"field": "x", "title": "call reduction %"},
               {"field": "y", "title": "success %"}]
    for star in (False, True):  # the star is drawn larger, on top (paper: "Stars/dashed lines")
        layers.append({
            "name": prefix + ("baseline_star" if star else "points"),
            "transform": [{"filter": f"datum.family {'==' if star else '!='} 'vla_only'"}],
            "mark": {"type": "point", "filled": True, "opacity": 1, "size": 360 if star else 70,
                     "stroke": "white", "strokeWidth": 0.6},
            "encoding": {"x": x_enc, "y": y_enc, "color": colour, "shape": shape,
                         "tooltip": tooltip}})
    for halo in (True, False):  # a white halo keeps labels readable over lines and bands
        paint = {"stroke": "white", "strokeWidth": 3, "strokeJoin": "round"} if halo else {}
        tag = "_halo" if halo else ""
        layers.append({  # one rho label per local fraction, above its highest point
            "name": f"{prefix}rho_labels{tag}",
            "mark": {"type": "text", "fontSize": 10, "dy": -10, "color": "#333333", **paint},
            "encoding": {"x": x_enc, "y": y_enc, "text": {"field": "top_label"}}})
        layers.append({  # families without rho (SP-VLA, RT-Cache, longer H): to the right
            "name": f"{prefix}side_labels{tag}",
            "mark": {"type": "text", "fontSize": 10, "dx": 8, "align": "left", "color": "#333333",
                     **paint},
            "encoding": {"x": x_enc, "y": y_enc, "text": {"field": "side_label"}}})
    return {"title": title, "width": width, "height": height,
            "data": {"values": _place_labels(points, 30 * (x_dom[1] - x_dom[0]) / width,
                                               28 * (y_dom[1] - y_dom[0]) / height)}, "layer": layers}


def _place_labels(points: list[dict], near_x: float, near_y: float) -> list[dict]:
    """Copies of points with top_label and side_label, so that labels do not collide.

    A rho label is drawn once above the highest of the points that share that rho and lie
    close together (near_x, near_y: data units of ~30 px; single and ensemble usually do);
    families without rho (SP-VLA, RT-Cache, longer H) are labelled right of each point."""
    out = [dict(p, top_label="", side_label="") for p in points]
    anchors: list[dict] = []
    for p in sorted(out, key=lambda q: -q["y"]):
        if p["family"] == "vla_only" or not p["label"]:
            continue
        if p.get("rho") is None:
            p["side_label"] = p["label"]
        elif not any(a["rho"] == p["rho"] and abs(a["x"] - p["x"]) < near_x
                     and a["y"] - p["y"] < near_y for a in anchors):
            p["top_label"] = p["label"]
            anchors.append(p)
    return out


def _summary_points(rows, table: str, families) -> dict[str, dict]:
    """Group summary rows by task: {task: {"baseline": pct, "points": [...], "families": set}}."""
    out: dict[str, dict] = {}
    for i, row in enumerate(rows):
        fam = text(row, "family", table, i)
        if fam not in families:
            continue
        task = str(row.get("task") or "ALL").strip()
        cond = text(row, "condition", table, i)
        sr = number(row, "success_rate", table, i, lo=0.0, hi=1.0)
        cr = number(row, "call_reduction", table, i, hi=1.0)
        rho = number(row, "rho", table, i, optional=True)
        entry = out.setdefault(task, {"baseline": None, "points": [], "families": set()})
        if fam == "vla_only":
            if entry["baseline"] is not None:
                raise ValueError(f"{table}: task {task!r} has more than one vla_only row (row {i})")
            entry["baseline"] = pct(sr)
            cr = 0.0   # the reference itself (paper: call reduction relative to VLA only)
        entry["families"].add(fam)
        entry["points"].append({"x": pct(cr), "y": pct(sr), "family": fam,
                                "family_label": style(fam)[0], "condition": cond,
                                "label": _point_label(fam, cond, rho), "rho": rho})
    for task, entry in out.items():
        if entry["baseline"] is None:
            raise ValueError(f"{table}: task {task!r} has no vla_only row (field 'family'), "
                             "needed for the star/dashed baseline")
        entry["points"].sort(key=lambda p: (p["family"], p["x"], p["condition"]))
    return out


def build_frontier(rows, out_dir, *, name: str = "frontier", families=FRONTIER_FAMILIES,
                   per_task: bool = True, title: str = "Success rate vs VLA-call reduction",
                   table: str = "summary") -> list[Path]:
    """Overall panel (task ALL) -> <name>.*; per-task panels -> <name>_tasks.* (if any)."""
    rows = require_rows(rows, table)
    groups = _summary_points(rows, table, set(families))
    if not groups:
        raise ValueError(f"{table}: no rows with field 'family' in {sorted(families)}")
    overall_key = "ALL" if "ALL" in groups else sorted(groups)[0]
    fams = _family_order(set().union(*(g["families"] for g in groups.values())))
    desc = "Stars/dashed line: VLA-only success; green/amber bands: >=95% / 90-95% retention"
    g = groups[overall_key]
    panel = frontier_panel(g["points"], g["baseline"], "", fams, width=520, height=340)
    panel.pop("title")
    written = write_figure(top_spec({"text": title, "subtitle": f"{overall_key}; labels: local "
                                     "fraction ρ"}, panel, description=desc), out_dir, name)
    tasks = sorted(t for t in groups if t != "ALL")
    if per_task and tasks:
        panels = [frontier_panel(groups[t]["points"], groups[t]["baseline"], t, fams,
                                 width=300, height=220, prefix=f"p{k}_")
                  for k, t in enumerate(tasks)]
        body = {"concat": panels, "columns": min(len(panels), 3),
                "resolve": {"scale": {"x": "independent", "y": "independent"}}}
        written += write_figure(top_spec({"text": f"{title} by task",
                                          "subtitle": "each panel uses its own VLA-only baseline"},
                                         body, description=desc), out_dir, f"{name}_tasks")
    return written


def build_baselines(rows, out_dir, *, name: str = "baselines", table: str = "summary") -> list[Path]:
    """ACT, SP-VLA and RT-Cache next to VLA-ULAP on the same plane (paper §4.2, the prior-methods comparison figure)."""
    return build_frontier(rows, out_dir, name=name, families=BASELINE_PLOT_FAMILIES, per_task=False,
                          title="VLA-ULAP vs prior methods", table=table)


def build_longer_chunk(chunk_rows, out_dir, *, ulap_rows=None, name: str = "longer_chunk",
                       table: str = "longer_chunk") -> list[Path]:
    """VLA only with longer executed horizons H' vs VLA-ULAP (paper App. ulap-chunk-length).

    Baseline: the vla_only/ALL row of ulap_rows if given, else the chunk row with the
    smallest exec_horizon (the VLA's own H; call reduction is relative to it)."""
    chunk_rows = require_rows(chunk_rows, table)
    chunks = []
    for i, row in enumerate(chunk_rows):
        h = number(row, "exec_horizon", table, i, lo=1.0)
        chunks.append({"h": h, "sr": number(row, "success_rate", table, i, lo=0.0, hi=1.0),
                       "cr": number(row, "call_reduction", table, i, hi=1.0),
                       "condition": text(row, "condition", table, i)})
    chunks.sort(key=lambda c: (c["h"], c["condition"]))
    points, baseline, base_h = [], None, None
    if ulap_rows is not None:
        ulap_rows = require_rows(ulap_rows, "summary")
        ulap_rows = [r for r in ulap_rows if str(r.get("task") or "ALL").strip() == "ALL"]
        groups = _summary_points(ulap_rows, "summary", set(FRONTIER_FAMILIES))
        if "ALL" not in groups:
            raise ValueError("summary: no task 'ALL' rows for the longer-chunk figure")
        baseline, points = groups["ALL"]["baseline"], list(groups["ALL"]["points"])
    else:
        first = chunks.pop(0)
        baseline, base_h = pct(first["sr"]), first["h"]
        points.append({"x": 0.0, "y": baseline, "family": "vla_only", "family_label":
                       style("vla_only")[0], "condition": first["condition"], "label": "", "rho": None})
    for c in chunks:
        if ulap_rows is not None and c["cr"] == 0.0:
            continue   # the VLA's own horizon: already drawn as the star from summary rows
        points.append({"x": pct(c["cr"]), "y": pct(c["sr"]), "family": "longer_chunk",
                       "family_label": style("longer_chunk")[0], "condition": c["condition"],
                       "label": f"H={c['h']:g}", "rho": None})
    fams = _family_order({p["family"] for p in points})
    base_label = "VLA only" + (f" H={base_h:g}" if base_h is not None else "")
    panel = frontier_panel(points, baseline, "", fams, width=520, height=340,
                           baseline_label=base_label)
    panel.pop("title")
    spec = top_spec({"text": "Local prediction vs longer open-loop chunks",
                     "subtitle": "labels: local fraction ρ (VLA-ULAP) or executed horizon H"},
                    panel, description="Call reduction relative to VLA only at its own horizon")
    return write_figure(spec, out_dir, name)


def build_benchmarks_frontier(summaries: dict, out_dir, *, name: str = "main_frontier",
                              families=FRONTIER_FAMILIES) -> list[Path]:
    """The report's main figure: one frontier panel (task ALL) per benchmark chain, side by side
    (paper Figs. ulap-fixed / jepa-ulap-fixed / cosmos-ulap-fixed: one panel per base policy x benchmark)."""
    if not summaries:
        raise ValueError("main frontier: no benchmark chains")
    panels = []
    groups = {}
    for label, rows in summaries.items():
        g = _summary_points([r for r in require_rows(rows, f"summary of {label}") if r.get("task") == "ALL"],
                            f"summary of {label}", set(families))
        if "ALL" in g:       # a chain without a grid (e.g. latency-aware runs only) has no frontier
            groups[label] = g["ALL"]
    if not groups:
        return []
    fams = set().union(*(g["families"] for g in groups.values()))
    order = _family_order(fams)
    for k, (label, g) in enumerate(groups.items()):
        panels.append(frontier_panel(g["points"], g["baseline"], label, order, width=300, height=230, prefix=f"b{k}_"))
    body = {"concat": panels, "columns": min(len(panels), 3),
            "resolve": {"scale": {"x": "independent", "y": "independent"}}}
    desc = "Stars/dashed line: VLA-only success; green/amber bands: >=95% / 90-95% retention"
    return write_figure(top_spec({"text": "Success rate vs VLA-call reduction per benchmark",
                                  "subtitle": "all tasks of each chain pooled; labels: local fraction ρ"},
                                 body, description=desc), out_dir, name)
