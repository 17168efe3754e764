"""What every `ulap` tool shares: an argument parser whose errors are one line, and the wrapper that
turns a library ValueError into `ulap NAME: error: ...` with exit status 2."""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence


class UsageError(ValueError):
    """A bad command line (one line)."""


class ToolParser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + exit
        raise UsageError(message)


def run_tool(prog: str, parser: ToolParser, body: Callable[[argparse.Namespace], int],
             argv: Sequence[str] | None) -> int:
    """Parse `argv` and run `body(args)`; bad arguments or input: one line on stderr, exit 2."""
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    try:
        return int(body(args) or 0)
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
