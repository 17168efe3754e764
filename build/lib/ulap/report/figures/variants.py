"""Variants vs the base on the success / VLA-call-reduction plane (paper App. "Ablation studies" figures:
one figure per ablation topic, one panel per predictor family: the full model and each variant connected over the local fractions, the star
and dashed line at VLA-only success, green/amber retention bands). Reuses `frontier_panel` and gives
each curve its own colour and shape instead of one per family.
"""
from __future__ import annotations

from pathlib import Path

from .common import STAR, number, pct, require_rows, rho_label, text, top_spec, write_figure
from .frontier import frontier_panel

BASE_STYLE = ("#F28C28", "circle")          # the full model: the paper's orange circles
VARIANT_STYLES = [("#1B9E9E", "square"), ("#6A51A3", "diamond"), ("#C2185B", "triangle-up"),
                  ("#3B75AF", "triangle-down"), ("#8C6D31", "cross"), ("#7F7F7F", "square")]


def _restyle(node, labels: list[str], colours: list[str], shapes: list[str]) -> None:
    """Point every colour/shape scale on `family_label` at the per-curve domain (in place)."""
    if isinstance(node, dict):
        for channel, values in (("color", colours), ("shape", shapes)):
            enc = node.get(channel)
            if isinstance(enc, dict) and enc.get("field") == "family_label":
                enc["scale"] = {"domain": labels, "range": values}
        for v in node.values():
            _restyle(v, labels, colours, shapes)
    elif isinstance(node, list):
        for v in node:
            _restyle(v, labels, colours, shapes)


def build_variants(rows, baseline: float, out_dir, *, name: str = "variants_frontier",
                   title: str = "Variants vs the base", table: str = "variants") -> list[Path]:
    """rows: VARIANTS rows (ulap.report.variants) of one ablation topic; baseline: the base's VLA-only
    success rate (fraction). One panel per family: the base and every variant over rho ->
    <name>.vl.json/.svg/.png."""
    rows = require_rows(rows, table)
    panels: dict[str, list[dict]] = {}
    variants: list[str] = []
    for i, row in enumerate(rows):
        variant, family = text(row, "variant", table, i), text(row, "family", table, i)
        rho = number(row, "rho", table, i, lo=0.0, hi=1.0)
        if variant not in variants:
            variants.append(variant)
        pts = panels.setdefault(family, [])
        for who, label in (("base", f"base ({family})"), ("variant", f"{variant} ({family})")):
            if who == "base" and any(p["family_label"] == label and p["rho"] == rho for p in pts):
                continue          # one base point per rho, shared by every variant of the panel
            pts.append({"x": pct(number(row, f"{who}_call_reduction", table, i, hi=1.0)),
                        "y": pct(number(row, f"{who}_success_rate", table, i, lo=0.0, hi=1.0)),
                        "family": "single", "family_label": label, "condition": f"{who}: {row['condition']}",
                        "label": rho_label(rho), "rho": rho})
    families = sorted(panels)
    labels = ["VLA only"] + [f"base ({f})" for f in families]
    colours, shapes = ["#222222"] + [BASE_STYLE[0]] * len(families), [STAR] + [BASE_STYLE[1]] * len(families)
    for k, v in enumerate(variants):
        colour, shape = VARIANT_STYLES[k % len(VARIANT_STYLES)]
        for f in families:
            labels.append(f"{v} ({f})")
            colours.append(colour)
            shapes.append(shape)
    star = {"x": 0.0, "y": pct(baseline), "family": "vla_only", "family_label": "VLA only",
            "condition": "vla_only", "label": "", "rho": None}
    out = []
    for k, (family, pts) in enumerate(panels.items()):
        out.append(frontier_panel(pts + [star], pct(baseline), f"{', '.join(variants)} vs base ({family})",
                                  ["vla_only", "single"], width=300, height=220, prefix=f"p{k}_"))
    body = {"concat": out, "columns": min(len(out), 3),
            "resolve": {"scale": {"x": "independent", "y": "independent"}}}
    _restyle(body, labels, colours, shapes)
    spec = top_spec({"text": title, "subtitle": "labels: local fraction ρ; each variant on the "
                     "base's initial states"}, body,
                    description="Star/dashed line: VLA-only success; green/amber: >=95% / 90-95% retention")
    return write_figure(spec, out_dir, name)
