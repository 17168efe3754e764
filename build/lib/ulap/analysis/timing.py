"""Where evaluation time goes: one episode's wall time split into simulation (env.step), rendering
(observations with camera images), VLA calls, local-path calls and everything else (the episode
loop, state reads, bookkeeping), summed per condition family. Wall clock: volatile by nature."""
from __future__ import annotations

from typing import Iterable, Mapping

PARTS = ("sim", "render", "vla", "local", "other")


def time_breakdown(rows: Iterable[Mapping]) -> list[dict]:
    """Per family (and ALL): episodes, total ms, and each part's ms and share of the total."""
    groups: dict[str, list[Mapping]] = {}
    for r in rows:
        groups.setdefault(str(r["family"]), []).append(r)
        groups.setdefault("ALL", []).append(r)
    out = []
    for family in sorted(groups, key=lambda f: (f == "ALL", f)):
        g = groups[family]
        total = sum(float(r["total_ms"]) for r in g)
        parts = {"sim": sum(float(r["sim_ms"]) for r in g), "render": sum(float(r["render_ms"]) for r in g),
                 "vla": sum(float(r["vla_ms_total"]) for r in g), "local": sum(float(r["local_ms_total"]) for r in g)}
        decide = sum(float(r["decide_ms"]) for r in g)
        parts["other"] = total - parts["sim"] - parts["render"] - decide + (decide - parts["vla"] - parts["local"])
        row = {"family": family, "episodes": len(g), "total_ms": total, "ms_per_episode": total / len(g)}
        for k in PARTS:
            row[f"{k}_ms"] = parts[k]
            row[f"{k}_share"] = parts[k] / total if total > 0 else None
        out.append(row)
    return out
