"""`ulap schedule --rho R (--decisions N | --risk FILE)`: print the V/L decision string (paper §3 fixed
accumulator; App. D credit scheduler when risk scores are given)."""
from __future__ import annotations

from typing import Iterable

from ulap.cli.common import ToolParser, run_tool
from ulap.control.schedulers import (
    DEFAULT_GAMMA,
    DEFAULT_THRESHOLD,
    check_count,
    credit_schedule,
    fixed_schedule,
    parse_fraction,
    read_risk_file,
)


def cli_main(argv: Iterable[str] | None = None) -> int:
    p = ToolParser(prog="ulap schedule", description="Print a VLA/local decision string.")
    p.add_argument("--rho", required=True, help="requested local fraction in (0, 1], e.g. 0.2 or 2/3")
    p.add_argument("--decisions", type=int, help="number of decisions (fixed scheduler)")
    p.add_argument("--risk", help="file with one risk score per post-initial decision (credit scheduler)")
    p.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, help="risk threshold (default 0.8)")
    p.add_argument("--gamma", type=float, default=DEFAULT_GAMMA, help="gap factor (default 1.2)")

    def body(args) -> int:
        rho = parse_fraction(args.rho)
        if args.risk is None:
            if args.decisions is None:
                raise ValueError("expected --decisions N or --risk FILE")
            out = fixed_schedule(rho, args.decisions)
        else:
            if args.decisions is not None:
                check_count(args.decisions)
            risks = read_risk_file(args.risk)
            if args.decisions is not None and args.decisions != len(risks) + 1:
                raise ValueError(f"{args.risk}: expected {args.decisions - 1} risk scores for "
                                 f"--decisions {args.decisions}, found {len(risks)}")
            out = credit_schedule(rho, risks, args.threshold, args.gamma)
        print(out)
        return 0
    return run_tool("ulap schedule", p, body, argv)
