"""Embedding risk score for the risk-aware scheduler (paper App. D "Risk score").

d_t = mean over the k = 32 nearest same-task training embeddings of max(0, 2 - 2 z.z_i), with
l2-normalized predictor embeddings; r_t = F_task(d_t), the frozen empirical CDF of that task's
validation distances (fraction of validation distances <= d_t), so r_t lies in [0, 1].
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

DEFAULT_K = 32  # App. D: N_32, the 32 nearest same-task training embeddings
FORMAT = "ulap.embedding_risk.v1"


def _normalize(emb, where: str) -> np.ndarray:
    arr = np.asarray(emb, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{where}: expected a non-empty 2-D array [N, D], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: embeddings must be finite")
    norms = np.linalg.norm(arr, axis=1, keepdims=True)
    if np.any(norms == 0):
        raise ValueError(f"{where}: embeddings must have non-zero norm")
    return arr / norms


class EmbeddingRisk:
    """Per-task nearest-neighbour distance and frozen empirical-CDF risk score."""

    def __init__(self):
        self.k = DEFAULT_K
        self.train: dict[str, np.ndarray] = {}  # task -> normalized training embeddings [N, D] float32
        self.calib: dict[str, np.ndarray] = {}  # task -> sorted validation distances [M] float64

    @property
    def tasks(self) -> list[str]:
        return sorted(self.train)

    def fit(self, train_emb: Mapping[str, np.ndarray], val_emb: Mapping[str, np.ndarray],
            k: int = DEFAULT_K) -> "EmbeddingRisk":
        """Store normalized training embeddings and calibrate each task's CDF on its validation distances."""
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"k: expected an integer >= 1, got {k!r}")
        if not train_emb:
            raise ValueError("train_emb: expected at least one task")
        if set(train_emb) != set(val_emb):
            raise ValueError(f"val_emb: expected the same tasks as train_emb {sorted(train_emb)}, "
                             f"got {sorted(val_emb)}")
        self.k, self.train, self.calib = k, {}, {}
        dims = set()
        for task in sorted(train_emb):
            train = _normalize(train_emb[task], f"train_emb[{task!r}]")
            if train.shape[0] < k:
                raise ValueError(f"train_emb[{task!r}]: expected at least k={k} embeddings, got {train.shape[0]}")
            dims.add(train.shape[1])
            self.train[task] = train.astype(np.float32)
            val = _normalize(val_emb[task], f"val_emb[{task!r}]")
            self.calib[task] = np.sort(self._distances(task, val))
        if len(dims) != 1:
            raise ValueError(f"train_emb: expected one embedding width for all tasks, got {sorted(dims)}")
        return self

    def _bank(self, task) -> np.ndarray:
        if task not in self.train:
            raise ValueError(f"task: expected one of {self.tasks}, got {task!r}")
        return self.train[task]

    def _distances(self, task, z_norm: np.ndarray) -> np.ndarray:
        """Mean k-NN distance for each row of an already normalized [B, D] array."""
        bank = self._bank(task)
        if z_norm.shape[1] != bank.shape[1]:
            raise ValueError(f"z: expected embedding width {bank.shape[1]}, got {z_norm.shape[1]}")
        out = np.empty(z_norm.shape[0], dtype=np.float64)
        k = self.k
        # one matrix-vector product per query, so a batch gives bit-identical values to single queries
        for i, row in enumerate(z_norm.astype(np.float32)):
            dist = np.maximum(0.0, 2.0 - 2.0 * (bank @ row).astype(np.float64))
            nearest = np.sort(np.partition(dist, k - 1)[:k])  # sorted: fixed summation order
            out[i] = nearest.sum() / k
        return out

    def distance(self, task, z):
        """d_t for one embedding [D] (float) or a batch [B, D] (array)."""
        arr = np.asarray(z, dtype=np.float64)
        single = arr.ndim == 1
        dist = self._distances(task, _normalize(arr[None] if single else arr, "z"))
        return float(dist[0]) if single else dist

    def risk_from_distance(self, task, d):
        """r_t = F_task(d): fraction of the task's validation distances <= d."""
        self._bank(task)
        calib = self.calib[task]
        ranks = np.searchsorted(calib, np.asarray(d, dtype=np.float64), side="right")
        r = ranks / calib.shape[0]
        return float(r) if np.ndim(r) == 0 else r

    def risk(self, task, z):
        """Risk score r_t in [0, 1] for one embedding [D] (float) or a batch [B, D] (array)."""
        return self.risk_from_distance(task, self.distance(task, z))

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        """Plain arrays (for safetensors) and JSON-able metadata; tasks are referenced by index."""
        if not self.train:
            raise ValueError("EmbeddingRisk: nothing to save, call fit() first")
        arrays, tasks = {}, self.tasks
        for i, task in enumerate(tasks):
            arrays[f"train.{i}"] = np.ascontiguousarray(self.train[task])
            arrays[f"calib.{i}"] = np.ascontiguousarray(self.calib[task])
        return arrays, {"format": FORMAT, "k": self.k, "tasks": tasks}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], meta: Mapping) -> "EmbeddingRisk":
        """Inverse of to_arrays(); the CDF stays frozen (no recalibration)."""
        if meta.get("format") != FORMAT:
            raise ValueError(f"meta.format: expected {FORMAT!r}, got {meta.get('format')!r}")
        k, tasks = meta.get("k"), meta.get("tasks")
        if not isinstance(k, int) or k < 1 or not isinstance(tasks, list) or not tasks:
            raise ValueError("meta: expected an integer k >= 1 and a non-empty task list")
        self = cls()
        self.k = k
        for i, task in enumerate(tasks):
            for key in (f"train.{i}", f"calib.{i}"):
                if key not in arrays:
                    raise ValueError(f"arrays: missing {key!r} for task {task!r}")
            train = np.asarray(arrays[f"train.{i}"], dtype=np.float32)
            calib = np.asarray(arrays[f"calib.{i}"], dtype=np.float64)
            if train.ndim != 2 or train.shape[0] < k or calib.ndim != 1 or calib.size == 0:
                raise ValueError(f"arrays: bad shapes for task {task!r}: train {train.shape}, calib {calib.shape}")
            if np.any(np.diff(calib) < 0):
                raise ValueError(f"arrays['calib.{i}']: expected sorted distances")
            self.train[task], self.calib[task] = train, calib
        return self
