"""`ulap view EPISODE.mcap [--out FILE.rrd]`: convert an episode MCAP into a rerun recording."""
from __future__ import annotations

from pathlib import Path

from ulap.cli.common import ToolParser, run_tool
from ulap.io.rerun import mcap_to_rrd


def cli_main(argv: list[str] | None = None) -> int:
    p = ToolParser(prog="ulap view", description="Convert an episode MCAP file to a rerun .rrd")
    p.add_argument("episode", help="episode .mcap file")
    p.add_argument("--out", help="output .rrd (default: next to the episode)")

    def body(args) -> int:
        src = Path(args.episode)
        out = Path(args.out) if args.out else src.with_suffix(".rrd")
        mcap_to_rrd(src, out)
        print(f"wrote {out} (open with: rerun {out})")
        return 0
    return run_tool("ulap view", p, body, argv)
