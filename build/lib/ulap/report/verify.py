"""Verification of a rendered report: every derived number of the frontier, per-task, latency and
baseline tables is re-read from report.md and recomputed from the per-episode rows (paper App. B
metrics: success rate, retention vs VLA-only, call reduction over all episodes)."""
from __future__ import annotations

from ulap.report.render import format_value, parse_markdown_tables

VERIFIED = ("success_rate", "retention", "call_reduction")
VERIFIED_TABLES = ("frontier", "frontier_tasks", "latency", "baselines")   # table ids (ulap.report.sections)


def recompute(episodes: list[dict]) -> dict:
    """(condition, task) -> success_rate, retention, call_reduction, straight from per-episode rows."""
    agg = {}
    for e in episodes:
        for task in (e["task"], "ALL"):
            a = agg.setdefault((e["condition"], task), {"n": 0, "s": 0, "v": 0, "family": e["family"],
                                                         "delay": e["delay_steps"]})
            a["n"] += 1
            a["s"] += int(e["success"])
            a["v"] += int(e["vla_calls"])
    out = {}
    for (cond, task), a in agg.items():
        ref_family = "latency_vla_only" if a["family"].startswith("latency") else "vla_only"
        ref = next((b for (c2, t2), b in agg.items() if t2 == task and b["family"] == ref_family
                    and (ref_family == "vla_only" or b["delay"] == a["delay"])), None)
        sr = a["s"] / a["n"]
        out[(cond, task)] = {"success_rate": sr,
                             "retention": sr / (ref["s"] / ref["n"]) if ref and ref["s"] else None,
                             "call_reduction": 1 - a["v"] / ref["v"] if ref and ref["v"] else None}
    return out


def verify(md_text: str, episodes: list[dict], prefix: str = "", suite_of: dict | None = None) -> list[str]:
    """Problems found in the tables of one chain (table ids `prefix` + a VERIFIED_TABLES id, and
    `frontier_suites` when `suite_of` maps each task to its suite)."""
    truth = recompute(episodes)
    if suite_of:
        truth.update({("suite", k[1], k[0]): v for k, v in recompute(
            [{**e, "task": suite_of[e["task"]]} for e in episodes]).items() if k[1] != "ALL"})
    problems, checked = [], 0
    tables = parse_markdown_tables(md_text)
    for t in tables:
        tid = t["id"][len(prefix):] if t["id"].startswith(prefix) else None
        if tid not in VERIFIED_TABLES + (("frontier_suites",) if suite_of else ()):
            continue
        cols = t["columns"]
        for row in t["rows"]:
            cell = dict(zip(cols, row))
            want = truth.get(("suite", cell["task"], cell["condition"]) if tid == "frontier_suites"
                             else (cell["condition"], cell["task"]))
            if want is None:
                problems.append(f"table {t['id']}: row {cell['condition']}/{cell['task']} has no episodes")
                continue
            for c in VERIFIED:
                expected = format_value(want[c], "percent:1")
                checked += 1
                if cell[c] != expected:
                    problems.append(f"table {t['id']}: {cell['condition']}/{cell['task']} {c} printed {cell[c]}, "
                                    f"recomputed {expected}")
    if prefix + VERIFIED_TABLES[0] not in {t["id"] for t in tables}:
        problems.append(f"report.md has no table with id {prefix + VERIFIED_TABLES[0]!r}")
    if not checked:
        problems.append("no derived numbers found to verify in report.md")
    return problems
