"""`ulap claims [--ledger FILE] [--out FILE.md]`: audit the paper's printed numbers; one line per claim;
exit 0 all fine, 1 any failure, 2 bad ledger."""
from __future__ import annotations

import sys
from typing import Sequence

from ulap.cli.common import ToolParser, run_tool
from ulap.report.claims import (
    DEFAULT_LEDGER,
    audit,
    load_ledger,
    summary,
    write_markdown,
)


def cli_main(argv: Sequence[str] | None = None) -> int:
    p = ToolParser(prog="ulap claims", description="Audit the paper's printed numbers.")
    p.add_argument("--ledger", default=str(DEFAULT_LEDGER))
    p.add_argument("--out", default=None, help="also write a markdown table here")

    def body(args) -> int:
        results = audit(load_ledger(args.ledger), args.ledger)
        for r in results:
            print(r.line())
        if args.out:
            write_markdown(results, args.out)
        bad = [r.id for r in results if not r.ok]
        print(f"ulap claims: {summary(results)}" + (f"; failing: {', '.join(bad)}" if bad else ""), file=sys.stderr)
        return 1 if bad else 0
    return run_tool("ulap claims", p, body, argv)
