"""The report's "Baselines in the hybrid framework" table (paper §4.2, the prior-methods comparison figure): VLA-only,
every ACT / SP-VLA / RT-Cache condition and the best VLA-ULAP ones, with success, retention, call reduction
(summary.csv, task ALL) and the time per successful episode of the comparison cost profiles
(comparison_costs.csv, ulap/analysis/comparison_costs.py). Speedup = VLA-only time / method time (the paper's
"gain": VLA-only cost divided by method cost, mean over successful episodes).
"""
from __future__ import annotations

from typing import Iterable, Mapping

from ulap.analysis.comparison_costs import LOCAL_PATH
from ulap.analysis.summary import PRIOR_METHODS, RETENTION_BAR

COLUMNS = ["condition", "family", "task", "selection", "episodes", "successes", "success_rate", "retention",
           "call_reduction", "profile", "time_per_success_s", "speedup"]
ULAP_FAMILIES = ("single", "ensemble", "risk", "risk_ensemble")
RETENTION = RETENTION_BAR


def _num(value):
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def best_ulap(summary: list[Mapping], retention: float = RETENTION) -> list[tuple[Mapping, str]]:
    """Per VLA-ULAP family: the largest call reduction at >= `retention` (ties: higher success, then
    name); if none qualifies, the highest success (ties: larger call reduction, then name)."""
    out = []
    for fam in ULAP_FAMILIES:
        mine = [r for r in summary if r["family"] == fam]
        ok = [r for r in mine if (_num(r["retention"]) or 0.0) >= retention]
        if ok:
            best = min(ok, key=lambda r: (-(_num(r["call_reduction"]) or 0.0), -_num(r["success_rate"]),
                                          r["condition"]))
            out.append((best, f"largest call reduction at >= {100 * retention:.0f}% retention"))
        elif mine:
            best = min(mine, key=lambda r: (-_num(r["success_rate"]), -(_num(r["call_reduction"]) or 0.0),
                                            r["condition"]))
            out.append((best, f"highest success (none at >= {100 * retention:.0f}% retention)"))
    return out


def baseline_table(summary_rows: Iterable[Mapping], comparison_cost_rows: Iterable[Mapping]) -> list[dict]:
    """COLUMNS rows, task ALL: vla_only, best VLA-ULAP per family, then every act / sp_vla / rt_cache condition."""
    summary = [r for r in summary_rows if r["task"] == "ALL"]
    costs = list(comparison_cost_rows)
    picked = [(r, "reference") for r in summary if r["family"] == "vla_only"] + best_ulap(summary)
    picked += [(r, "every setting") for r in summary if r["family"] in PRIOR_METHODS]   # paper §4.2
    ref_time = None
    for c in costs:
        if c["family"] == "vla_only" and _num(c["time_per_success_s"]) is not None:
            ref_time = _num(c["time_per_success_s"])
            break
    out = []
    for r, why in picked:
        path = LOCAL_PATH.get(r["family"])
        cost = next((c for c in costs if c["condition"] == r["condition"] and (r["family"] == "vla_only" or
                     _profile_path(c, costs) == path)), None)
        t = _num(cost["time_per_success_s"]) if cost else None
        out.append({"condition": r["condition"], "family": r["family"], "task": "ALL", "selection": why,
                    **{k: r[k] for k in ("episodes", "successes", "success_rate", "retention", "call_reduction")},
                    "profile": cost["profile"] if cost and t is not None else "",
                    "time_per_success_s": "" if t is None else t,
                    "speedup": ref_time / t if t and ref_time is not None else ""})
    return out


def _profile_path(cost: Mapping, costs: list[Mapping]) -> str | None:
    """The local path a comparison profile prices: that of the non-reference conditions listed under it."""
    fams = {LOCAL_PATH.get(c["family"]) for c in costs if c["profile"] == cost["profile"] and c["family"] != "vla_only"}
    return fams.pop() if len(fams) == 1 else None
