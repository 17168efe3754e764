"""Candidate routing signals for adaptive scheduling (paper App. D "Candidate signals"), each mapped to
a risk in [0, 1] by a per-task empirical CDF calibrated on validation episodes (`fit_task_cdfs`):

  image change   `image_change`  - encoder grid pooled to 2x2 per camera, cells l2-normalized,
                                   mean squared distance between current and previous cells;
  action change  `action_change` - RMS of (ULAP's predicted chunk - last executed chunk), aligned by
                                   relative step, divided by the training action std (gripper included);
  embedding risk (given)         - the kNN-32 distance d_t of `ulap.control.risk`.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

SIGNALS = ("image_change", "action_change", "embedding_risk")  # App. D, Table "adaptive-offline" columns
_STD_FLOOR = 1e-6  # a constant training dimension is standardized by 1 instead of ~0


# ---------------------------------------------------------------- calibration (per-task empirical CDF)
class EmpiricalCDF:
    """Frozen empirical CDF F(x) = fraction of calibration values <= x (App. D "Risk score")."""

    def __init__(self, values, where: str = "values"):
        arr = np.asarray(values, dtype=np.float64).ravel()
        if arr.size == 0 or not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: expected a non-empty array of finite calibration values")
        self.sorted = np.sort(arr)

    def __call__(self, x):
        ranks = np.searchsorted(self.sorted, np.asarray(x, dtype=np.float64), side="right")
        r = ranks / self.sorted.shape[0]
        return float(r) if np.ndim(r) == 0 else r


def fit_task_cdfs(values_by_task: Mapping[str, Sequence[float]]) -> dict[str, EmpiricalCDF]:
    """One frozen CDF per task from that task's validation signal values."""
    if not values_by_task:
        raise ValueError("values_by_task: expected at least one task")
    return {task: EmpiricalCDF(values_by_task[task], f"values_by_task[{task!r}]") for task in sorted(values_by_task)}




# ---------------------------------------------------------------- signal functions (App. D "Candidate signals")
def adaptive_avg_pool2d(grid: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Adaptive average pooling of [..., H, W] (bins [floor(i H/o), ceil((i+1) H/o)), as in torch)."""
    h, w = grid.shape[-2:]
    rows = []
    for i in range(out_h):
        r0, r1 = (i * h) // out_h, -((-(i + 1) * h) // out_h)
        cols = []
        for j in range(out_w):
            c0, c1 = (j * w) // out_w, -((-(j + 1) * w) // out_w)
            cols.append(grid[..., r0:r1, c0:c1].mean(axis=(-2, -1)))
        rows.append(np.stack(cols, axis=-1))
    return np.stack(rows, axis=-2)


def _cells(features, where: str, channels_first: bool) -> np.ndarray:
    arr = np.asarray(features, dtype=np.float64)
    if arr.ndim != 4 or min(arr.shape) < 1:
        layout = "[cams, F, h, w]" if channels_first else "[cams, h, w, F]"
        raise ValueError(f"{where}: expected encoder grids {layout}, got shape {arr.shape}")
    if not channels_first:
        arr = np.moveaxis(arr, -1, 1)
    if arr.shape[2] < 2 or arr.shape[3] < 2:
        raise ValueError(f"{where}: expected a spatial grid of at least 2x2, got {arr.shape[2]}x{arr.shape[3]}")
    pooled = adaptive_avg_pool2d(arr, 2, 2)                      # App. D: 7x7 token grid -> 2x2 per camera
    cells = pooled.reshape(arr.shape[0], arr.shape[1], 4).transpose(0, 2, 1)  # [cams, 4, F]
    norms = np.linalg.norm(cells, axis=-1, keepdims=True)
    return cells / np.where(norms > 0, norms, 1.0)               # "normalize each cell's feature"


def image_change(previous, current, channels_first: bool = True) -> float:
    """Mean squared distance between matching l2-normalized 2x2 cells of two boundaries' encoder grids.
    `previous`/`current`: [cams, F, h, w] (EfficientNet layout) or [cams, h, w, F] with channels_first=False."""
    prev = _cells(previous, "previous", channels_first)
    cur = _cells(current, "current", channels_first)
    if prev.shape != cur.shape:
        raise ValueError(f"current: expected the shape of previous {prev.shape}, got {cur.shape}")
    return float(np.mean(np.sum((cur - prev) ** 2, axis=-1)))


def image_change_series(features, channels_first: bool = True) -> np.ndarray:
    """Signal for decisions 1..D-1 from encoder grids at every decision [D, cams, ...]: [D-1]."""
    arr = np.asarray(features)
    if arr.ndim != 5 or arr.shape[0] < 1:
        raise ValueError(f"features: expected [D, cams, F, h, w] encoder grids, got shape {arr.shape}")
    return np.array([image_change(arr[t - 1], arr[t], channels_first) for t in range(1, arr.shape[0])])


def _stats(action_mean, action_std, dim: int) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(action_mean, dtype=np.float64)
    std = np.asarray(action_std, dtype=np.float64)
    if mean.shape != (dim,) or std.shape != (dim,):
        raise ValueError(f"action_mean/action_std: expected shape ({dim},), got {mean.shape} and {std.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0)):
        raise ValueError("action_std: expected finite, non-negative training standard deviations")
    return mean, np.where(std > _STD_FLOOR, std, 1.0)


def action_change(predicted, last_executed, action_std) -> float:
    """RMS of (predicted - last executed) / training std over the aligned steps (App. D), gripper included.
    `predicted` [H, Da], `last_executed` [H', Da]; step k is compared with step k, min(H, H') steps."""
    pred = np.asarray(predicted, dtype=np.float64)
    last = np.asarray(last_executed, dtype=np.float64)
    if pred.ndim != 2 or last.ndim != 2 or pred.shape[1] != last.shape[1] or 0 in pred.shape + last.shape:
        raise ValueError(f"predicted/last_executed: expected [H, Da] chunks of one width, "
                         f"got {pred.shape} and {last.shape}")
    _, std = _stats(np.zeros(pred.shape[1]), action_std, pred.shape[1])
    n = min(pred.shape[0], last.shape[0])
    diff = (pred[:n] - last[:n]) / std
    return float(np.sqrt(np.mean(diff ** 2)))


def action_change_series(teacher, predicted, action_std, steps=None) -> np.ndarray:
    """Signal for decisions 1..D-1 of a recorded trajectory: ULAP's chunk at t vs the executed chunk at t-1."""
    teach = np.asarray(teacher, dtype=np.float64)
    pred = np.asarray(predicted, dtype=np.float64)
    valid = _steps(steps, teach.shape[0], teach.shape[1], "steps")
    return np.array([action_change(pred[t], teach[t - 1][:valid[t - 1]], action_std)
                     for t in range(1, teach.shape[0])])


# ---------------------------------------------------------------- trajectories and errors
def _steps(steps, d: int, h: int, where: str) -> np.ndarray:
    if steps is None:
        return np.full(d, h, dtype=np.int64)
    arr = np.asarray(steps)
    if arr.shape != (d,) or not np.issubdtype(arr.dtype, np.integer) or np.any(arr < 1) or np.any(arr > h):
        raise ValueError(f"{where}: expected [{d}] integers in 1..{h} (valid steps per chunk), got {steps!r}")
    return arr.astype(np.int64)
