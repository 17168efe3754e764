"""`ulap energy TRACE.csv --calls N (--idle-watts P | --idle-trace IDLE.csv ...)`: idle-subtracted energy
per call from a power trace (paper App. B, "A6000--Jetson cost model")."""
from __future__ import annotations

import json
import sys
from typing import Sequence

from ulap.analysis.energy import energy_per_call, idle_power, read_trace
from ulap.cli.common import ToolParser, run_tool


def cli_main(argv: Sequence[str] | None = None) -> int:
    p = ToolParser(prog="ulap energy", description="Idle-subtracted energy per call from a power trace (time,watts).")
    p.add_argument("trace", help="active-window CSV with columns time (s), watts")
    p.add_argument("--calls", type=int, required=True, help="completed calls in the window (N)")
    idle = p.add_mutually_exclusive_group(required=True)
    idle.add_argument("--idle-watts", type=float, help="resident-model idle power P_idle (W)")
    idle.add_argument("--idle-trace", action="append", help="idle CSV (repeat for before/after windows)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")

    def body(args) -> int:
        times, watts = read_trace(args.trace)
        if args.calls < 1:
            raise ValueError(f"--calls {args.calls}: expected an integer >= 1")
        p_idle = args.idle_watts if args.idle_trace is None else idle_power([read_trace(t) for t in args.idle_trace])
        res = energy_per_call(times, watts, args.calls, p_idle)
        if res["energy_per_call_j"] < 0:
            print("warning: active energy is below idle energy; the energy per call is negative", file=sys.stderr)
        if args.json:
            print(json.dumps(res, sort_keys=True))
        else:
            print(f"{res['energy_per_call_j']:.6g} J per call  (E_active {res['active_energy_j']:.6g} J over "
                  f"{res['duration_s']:.6g} s, P_idle {res['idle_watts']:.6g} W, N {res['calls']})")
        return 0
    return run_tool("ulap energy", p, body, argv)
