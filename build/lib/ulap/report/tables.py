"""Every table a report can show, by id, with where its rows come from; `table()` builds one and refuses
an id not listed here (the README's table map is checked against this registry by a test).

In a report of several chains a chain's ids carry its name (`metaworld.frontier`)."""
from __future__ import annotations

TABLES = {
    # the report's opening part (ulap/report/overview.py)
    "main": "ulap/report/overview.py",
    "bases": "ulap/report/overview.py",
    "findings": "ulap/report/overview.py",
    "real_robot": "ulap/report/overview.py",
    "longer_scenes": "ulap/report/overview.py",
    # one chain's part (ulap/report/sections.py lays them out)
    "teacher": "stages/collect.py (rows), ulap/report/sections.py",
    "audit": "ulap/sim/initial_states.py (rows), ulap/report/sections.py",
    "frontier": "ulap/analysis/summary.py (rows), ulap/control/conditions.py (conditions)",
    "frontier_tasks": "ulap/analysis/summary.py (rows), ulap/control/conditions.py (conditions)",
    "frontier_suites": "ulap/analysis/summary.py (rows), ulap/control/conditions.py (conditions)",
    "latency": "ulap/analysis/summary.py (rows), ulap/control/conditions.py (conditions)",
    "latency_paper": "ulap/report/sections.py",
    "single_vs_ensemble": "ulap/analysis/summary.py paired_comparisons",
    "fixed_vs_risk": "ulap/analysis/summary.py paired_comparisons",
    "longer_chunk": "ulap/analysis/summary.py longer_chunk_table",
    "baselines": "ulap/report/baselines_table.py",
    "act_size": "ulap/baselines/act/model.py",
    "replay": "ulap/analysis/offline/replay.py",
    "plan": "ulap/analysis/planner.py",
    "costs": "ulap/analysis/costs.py",
    "claims": "ulap/report/claims.py",
    # the variants report (variants.md)
    "variants_frontier": "ulap/report/variants.py",
    "variants_findings": "ulap/report/variants.py",
    "variants_cliff": "ulap/report/variants.py",
}


def table(table_id: str, caption: str, rows, spec, keys) -> dict:
    """A report table: `spec` is [(column, format)], rows are dicts read by column name."""
    if table_id not in TABLES:
        raise ValueError(f"report table {table_id!r} is not in ulap/report/tables.py TABLES")
    return {"id": table_id, "caption": caption, "columns": [c for c, _ in spec],
            "rows": [[r.get(c, "") for c, _ in spec] for r in rows], "formats": dict(spec), "source_keys": keys}
