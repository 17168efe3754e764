"""Offline comparison of adaptive routing signals with fixed scheduling (paper App. D "Offline comparison").

Held-out recorded teacher trajectories are replayed with their observations and executed histories
fixed. At every decision ULAP's predicted chunk (from the recorded history) is compared with the
recorded teacher chunk in training-standardized action coordinates: a local decision incurs that
prediction error, a VLA decision none. Each candidate schedule (credit scheduler driven by one signal,
or the oracle of `ulap.analysis.offline.oracle`) is compared with fixed scheduling up to the last boundary at which
their cumulative VLA-call counts agree, initial call included (the matched-prefix rule); RMSE pools
all retained chunks of a task; reductions are averaged equally over tasks and requested fractions.
The signals are in `ulap.analysis.offline.signals`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from ulap.analysis.offline.oracle import oracle_schedule
from ulap.analysis.offline.signals import (
    SIGNALS,
    EmpiricalCDF,
    _stats,
    _steps,
    fit_task_cdfs,
)
from ulap.control.schedulers import (
    credit_schedule,
    fixed_schedule,
    format_fraction,
    parse_fraction,
)
from ulap.io.tables import REPLAY, REPLAY_DETAILS

ORACLE = "oracle"
DEFAULT_FRACTIONS = ("0.2", "0.3", "0.4", "0.5", "0.6", "0.7", "0.8", "0.9")  # App. D: 0.2-0.9
TABLE_COLUMNS = REPLAY.names
DETAIL_COLUMNS = REPLAY_DETAILS.names


@dataclass(frozen=True)
class ReplayTrajectory:
    """One recorded test-split episode. teacher/predicted: [D, H, Da] raw action units (predicted = ULAP's
    chunk at each decision given the recorded history; its value at VLA decisions is never used);
    signals: name -> raw values [D-1] for decisions 1..D-1; steps: [D] valid steps (last chunk may be partial)."""
    task: str
    teacher: np.ndarray
    predicted: np.ndarray
    signals: Mapping[str, np.ndarray] = field(default_factory=dict)
    steps: np.ndarray | None = None

    def __post_init__(self):
        where = f"trajectory of task {self.task!r}"
        teach = np.asarray(self.teacher, dtype=np.float64)
        pred = np.asarray(self.predicted, dtype=np.float64)
        if teach.ndim != 3 or 0 in teach.shape:
            raise ValueError(f"{where}: teacher: expected [D, H, Da], got shape {teach.shape}")
        if pred.shape != teach.shape:
            raise ValueError(f"{where}: predicted: expected shape {teach.shape}, got {pred.shape}")
        if not (np.all(np.isfinite(teach)) and np.all(np.isfinite(pred))):
            raise ValueError(f"{where}: teacher/predicted contain NaN or inf")
        sig = {}
        for name in sorted(self.signals):
            arr = np.asarray(self.signals[name], dtype=np.float64)
            if arr.shape != (teach.shape[0] - 1,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"{where}: signals[{name!r}]: expected {teach.shape[0] - 1} finite values "
                                 f"(decisions 1..D-1), got shape {arr.shape}")
            sig[name] = arr
        object.__setattr__(self, "teacher", teach)
        object.__setattr__(self, "predicted", pred)
        object.__setattr__(self, "signals", sig)
        object.__setattr__(self, "steps", _steps(self.steps, teach.shape[0], teach.shape[1], f"{where}: steps"))

    @property
    def decisions(self) -> int:
        return self.teacher.shape[0]


def fit_signal_cdfs(trajectories: Iterable[ReplayTrajectory],
                    signals: Sequence[str] = SIGNALS) -> dict[str, dict[str, EmpiricalCDF]]:
    """signal -> task -> CDF, calibrated on the raw signals of (validation) trajectories."""
    pooled: dict[str, dict[str, list]] = {s: {} for s in signals}
    for traj in trajectories:
        for s in signals:
            if s not in traj.signals:
                raise ValueError(f"trajectory of task {traj.task!r}: missing signal {s!r}")
            pooled[s].setdefault(traj.task, []).append(traj.signals[s])
    return {s: fit_task_cdfs({t: np.concatenate(v) for t, v in by_task.items()}) for s, by_task in pooled.items()}


def decision_errors(traj: ReplayTrajectory, action_mean, action_std) -> tuple[np.ndarray, np.ndarray]:
    """Per decision: summed squared standardized error if local [D], and element count [D] (App. D)."""
    _, std = _stats(action_mean, action_std, traj.teacher.shape[2])
    diff = (traj.predicted - traj.teacher) / std  # the mean cancels in a difference
    mask = np.arange(traj.teacher.shape[1])[None, :] < traj.steps[:, None]  # [D, H]
    sq = np.where(mask[..., None], diff ** 2, 0.0).sum(axis=(1, 2))
    return sq, traj.steps * traj.teacher.shape[2]


def matched_prefix_length(candidate: str, reference: str) -> int:
    """Decisions kept: the last boundary k at which both schedules' cumulative VLA counts agree (App. D),
    counting the initial call; k >= 1 because both start with 'V'."""
    if len(candidate) != len(reference) or not candidate:
        raise ValueError(f"schedules: expected two non-empty strings of equal length, "
                         f"got {len(candidate)} and {len(reference)}")
    if candidate[0] != "V" or reference[0] != "V" or set(candidate + reference) - {"V", "L"}:
        raise ValueError(f"schedules: expected V/L strings starting with 'V', got {candidate!r} and {reference!r}")
    cand = np.cumsum(np.frombuffer(candidate.encode(), dtype=np.uint8) == ord("V"))
    ref = np.cumsum(np.frombuffer(reference.encode(), dtype=np.uint8) == ord("V"))
    return int(np.flatnonzero(cand == ref)[-1]) + 1


def local_error(schedule: str, sq: np.ndarray, k: int) -> float:
    """Summed squared error of the local decisions among the first k."""
    local = np.frombuffer(schedule[:k].encode(), dtype=np.uint8) == ord("L")
    return float(np.sum(sq[:k][local]))


def _reduction(cand_sq: float, fixed_sq: float) -> float:
    """100 (1 - RMSE_cand / RMSE_fixed); 0 when both are zero, NaN when only the reference is zero."""
    if fixed_sq == 0.0:
        return 0.0 if cand_sq == 0.0 else math.nan
    return 100.0 * (1.0 - math.sqrt(cand_sq) / math.sqrt(fixed_sq))  # same element count cancels


def replay_compare(trajectories: Sequence[ReplayTrajectory], cdfs: Mapping[str, Mapping[str, EmpiricalCDF]],
                   action_mean, action_std, fractions: Sequence = DEFAULT_FRACTIONS,
                   signals: Sequence[str] = SIGNALS, threshold: float = 0.8, gamma: float = 1.2,
                   oracle: bool = True) -> tuple[list[dict], list[dict]]:
    """Table rows (signal, fraction or 'mean', rmse_reduction_pct) and per-(signal, fraction, task) details.
    cdfs: signal -> task -> frozen validation CDF (see `fit_signal_cdfs`)."""
    if not trajectories:
        raise ValueError("trajectories: expected at least one recorded test trajectory")
    rhos = [parse_fraction(f) for f in fractions]
    names = list(signals) + ([ORACLE] if oracle else [])
    errors = [decision_errors(t, action_mean, action_std) for t in trajectories]
    risks = []  # per trajectory: signal -> risk [D-1]
    for traj in trajectories:
        per = {}
        for s in signals:
            if s not in traj.signals:
                raise ValueError(f"trajectory of task {traj.task!r}: missing signal {s!r}")
            if s not in cdfs or traj.task not in cdfs[s]:
                raise ValueError(f"cdfs: no calibration for signal {s!r} and task {traj.task!r}")
            per[s] = np.asarray(cdfs[s][traj.task](traj.signals[s]), dtype=np.float64).reshape(-1)
        risks.append(per)
    # (signal, rho, task) -> [candidate sq, fixed sq, count, retained decisions, decisions, episodes]
    acc: dict[tuple, list] = {}
    for traj, (sq, count), per in zip(trajectories, errors, risks):
        d = traj.decisions
        for rho in rhos:
            fixed = fixed_schedule(rho, d)
            for name in names:
                if name == ORACLE:
                    cand = oracle_schedule(sq, rho, gamma=gamma)
                else:
                    cand = credit_schedule(rho, per[name].tolist(), threshold, gamma)
                k = matched_prefix_length(cand, fixed)
                a = acc.setdefault((name, rho, traj.task), [0.0, 0.0, 0, 0, 0, 0])
                a[0] += local_error(cand, sq, k)
                a[1] += local_error(fixed, sq, k)
                a[2] += int(count[:k].sum())
                a[3] += k
                a[4] += d
                a[5] += 1
    tasks = sorted({t.task for t in trajectories})
    details, table = [], []
    for name in names:
        every = []
        for rho in rhos:
            per_task = []
            for task in tasks:
                c_sq, f_sq, n, kept, dec, eps = acc[(name, rho, task)]
                red = _reduction(c_sq, f_sq)
                per_task.append(red)
                details.append({"signal": name, "fraction": format_fraction(rho), "task": task,
                                "rmse_candidate": math.sqrt(c_sq / n), "rmse_fixed": math.sqrt(f_sq / n),
                                "rmse_reduction_pct": red, "retained_decisions": kept, "decisions": dec,
                                "episodes": eps})
            table.append({"signal": name, "fraction": format_fraction(rho), "rmse_reduction_pct": _nanmean(per_task)})
            every.extend(per_task)
        table.append({"signal": name, "fraction": "mean", "rmse_reduction_pct": _nanmean(every)})
    return table, details


def _nanmean(values: list[float]) -> float:
    kept = [v for v in values if not math.isnan(v)]
    return float(np.mean(kept)) if kept else math.nan
