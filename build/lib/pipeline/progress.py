"""Progress lines on stderr: items done, rate, ETA (rate-limited)."""
from __future__ import annotations

import sys
import time


def fmt_seconds(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    def __init__(self, desc: str, total: int, every_s: float = 2.0, stream=None):
        self.desc, self.total, self.every_s = desc, total, every_s
        self.stream = stream or sys.stderr
        self.done = 0
        self.t0 = time.monotonic()
        self._last = 0.0

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if self.done >= self.total or now - self._last >= self.every_s:
            self._last = now
            elapsed = now - self.t0
            rate = self.done / elapsed if elapsed > 0 else 0.0
            eta = (self.total - self.done) / rate if rate > 0 else float("nan")
            eta_s = fmt_seconds(eta) if eta == eta else "?"
            print(f"[{self.desc}] {self.done}/{self.total} ({100 * self.done / max(self.total, 1):.0f}%) "
                  f"{rate:.2f}/s elapsed {fmt_seconds(elapsed)} ETA {eta_s}", file=self.stream, flush=True)
