"""Idle-subtracted energy per call from a power trace (paper App. B, "A6000--Jetson cost model").

For active duration T and N completed calls, e = (E_active - P_idle T) / N, where E_active integrates
power over a continuous-inference window (trapezoid rule) and P_idle is resident-model idle power,
given directly or measured from idle traces taken before/after the window (their pooled mean power).
Trace CSV: a header with columns `time` (seconds, strictly increasing) and `watts`.

    ulap energy TRACE.csv --calls N (--idle-watts P | --idle-trace IDLE.csv [--idle-trace ...]) [--json]
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Sequence


class TraceError(ValueError):
    """A power trace or argument is malformed (one line, naming the file and row)."""


def read_trace(path: str | Path) -> tuple[list[float], list[float]]:
    """(times, watts) from a CSV with `time` and `watts` columns; rows are numbered from 1 after the header."""
    path = str(path)
    try:
        f = open(path, newline="")
    except OSError as exc:
        raise TraceError(f"{path}: cannot read power trace ({exc.strerror})") from None
    with f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        for col in ("time", "watts"):
            if col not in cols:
                raise TraceError(f"{path}: missing column '{col}' (expected header 'time,watts', got {','.join(cols) or 'nothing'})")
        times, watts = [], []
        for i, row in enumerate(reader, start=1):
            try:
                t, w = float(row["time"]), float(row["watts"])
            except (TypeError, ValueError):
                raise TraceError(f"{path}: row {i}: time={row['time']!r}, watts={row['watts']!r}, expected numbers") from None
            if not (math.isfinite(t) and math.isfinite(w)):
                raise TraceError(f"{path}: row {i}: non-finite value")
            if times and t <= times[-1]:
                raise TraceError(f"{path}: row {i}: time {t} is not after the previous row's {times[-1]} "
                                 "(time must be strictly increasing)")
            times.append(t)
            watts.append(w)
    if len(times) < 2:
        raise TraceError(f"{path}: need at least 2 samples, got {len(times)}")
    return times, watts


def integrate(times: Sequence[float], watts: Sequence[float]) -> float:
    """Energy in joules by the trapezoid rule."""
    return sum((times[i + 1] - times[i]) * (watts[i] + watts[i + 1]) / 2.0 for i in range(len(times) - 1))


def idle_power(traces: Sequence[tuple[Sequence[float], Sequence[float]]]) -> float:
    """Pooled mean idle power: total idle energy / total idle duration."""
    energy = sum(integrate(t, w) for t, w in traces)
    duration = sum(t[-1] - t[0] for t, _ in traces)
    return energy / duration


def energy_per_call(times: Sequence[float], watts: Sequence[float], calls: int, idle_watts: float) -> dict:
    """e = (E_active - P_idle T) / N with the window's T and E_active; all values in SI units."""
    if isinstance(calls, bool) or not isinstance(calls, int) or calls < 1:
        raise TraceError(f"calls = {calls!r}, expected an integer >= 1")
    if not math.isfinite(idle_watts) or idle_watts < 0:
        raise TraceError(f"idle power = {idle_watts!r}, expected a finite number >= 0")
    active = integrate(times, watts)
    duration = times[-1] - times[0]
    return {"energy_per_call_j": (active - idle_watts * duration) / calls, "active_energy_j": active,
            "duration_s": duration, "mean_active_watts": active / duration, "idle_watts": idle_watts,
            "calls": calls}
