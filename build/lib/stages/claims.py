"""`claims` stage: audit the paper's printed numbers against their primitive counts."""
from __future__ import annotations

import csv

from ulap.io.tables import CLAIMS
from ulap.report.claims import audit, load_ledger, summary, write_markdown


def run(ctx):
    rel = ctx.params["claims"]["ledger"]
    results = audit(load_ledger(ctx.data_path(rel)), rel)
    write_markdown(results, ctx.output("claims.md"))
    with open(ctx.output("claims.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CLAIMS.names)  # csv.writer's default \r\n line ends, kept for byte stability
        for r in results:
            w.writerow([r.id, r.status, r.reported, r.recomputed, r.rule, r.where, r.note])
    bad = [r.id for r in results if not r.ok]
    ctx.count("claims", len(results))
    for status in sorted({r.status for r in results}):
        ctx.count(f"claims_{status.lower()}", sum(r.status == status for r in results))
    ctx.log(summary(results))
    ctx.require("no unexpected mismatch", not bad, f"claims failing the audit: {', '.join(bad)}")
