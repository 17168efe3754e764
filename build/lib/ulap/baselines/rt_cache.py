"""Standalone RT-Cache retrieval baseline (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison"; Kwon et al.).

Per-task memory of training-split successful teacher frames, keyed by frozen encoder features of the
primary camera (l2-normalized). A query is normalized the same way, its exact cosine top-5 frames are
found, and the chunks of executed teacher actions that followed those frames are averaged. Chunk lengths
4/6/8/12/16 are swept; retrieval starts at the first decision, with no VLA call or fallback. In-memory
search (as in the paper's LIBERO implementation), not RT-Cache's database stack.
Frames closer than `length` steps to their episode's end are padded by repeating its final action
(`following_chunks`). The closed-loop controller combines the top-5 chunks exactly as the ULAP ensemble
combines its members (`ulap.predictor.ensemble.combine_chunks`: clipped to the action bounds, equal-weight
float32 mean over all steps and dimensions, then the evaluator's gripper binarization to the gripper's
bounds at their middle, robosuite's >= 0 -> +1 and < 0 -> -1; gripper dims and bounds from the
benchmark's action layout; paper App. B "Optional ensemble" and VLA-JEPA "Ensemble": "The averaged action chunk is passed
through the evaluator's usual gripper binarization"). Neither the runner nor the simulator binarizes, so
a fractional averaged gripper would otherwise reach the robot. `RTCache.query` is the plain average.
"""
from __future__ import annotations

from typing import Callable, Mapping

import numpy as np

from ulap.predictor.ensemble import combine_chunks

TOP_K = 5                          # App. B: averages the top-five chunks
CHUNK_LENGTHS = (4, 6, 8, 12, 16)  # App. B: chunk-length sweep
FORMAT = "ulap.rt_cache.v1"


def _normalize(arr: np.ndarray, where: str) -> np.ndarray:
    norms = np.linalg.norm(arr, axis=-1, keepdims=True)
    if np.any(norms == 0):
        raise ValueError(f"{where}: features must have non-zero norm")
    return arr / norms


def following_chunks(actions, length: int = max(CHUNK_LENGTHS)) -> np.ndarray:
    """For each frame i of one episode, the next `length` executed actions actions[i:i+length],
    padded with the episode's final action: [T, Da] -> [T, length, Da]."""
    arr = np.asarray(actions, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"actions: expected [T, Da] executed actions of one episode, got shape {arr.shape}")
    if isinstance(length, bool) or not isinstance(length, int) or length < 1:
        raise ValueError(f"length: expected an integer >= 1, got {length!r}")
    idx = np.minimum(np.arange(arr.shape[0])[:, None] + np.arange(length)[None, :], arr.shape[0] - 1)
    return arr[idx]


class RTCache:
    """task -> (normalized keys [N, F] float32, following chunks [N, L_max, Da] float32)."""

    def __init__(self, keys: Mapping[str, np.ndarray], chunks: Mapping[str, np.ndarray], top_k: int = TOP_K):
        self.keys = dict(keys)
        self.chunks = dict(chunks)
        self.top_k = top_k

    @classmethod
    def build(cls, keys_by_task: Mapping[str, np.ndarray], following_chunks_by_task: Mapping[str, np.ndarray],
              top_k: int = TOP_K) -> "RTCache":
        """keys_by_task[task]: [N, F] primary-camera features of stored frames; following_chunks_by_task[task]:
        [N, L_max, Da] actions executed from each frame on (see `following_chunks`)."""
        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
            raise ValueError(f"top_k: expected an integer >= 1, got {top_k!r}")
        if not keys_by_task or set(keys_by_task) != set(following_chunks_by_task):
            raise ValueError(f"following_chunks_by_task: expected the tasks of keys_by_task {sorted(keys_by_task)}, "
                             f"got {sorted(following_chunks_by_task)}")
        keys, chunks, widths = {}, {}, set()
        for task in sorted(keys_by_task):
            k = np.asarray(keys_by_task[task], dtype=np.float64)
            c = np.asarray(following_chunks_by_task[task], dtype=np.float32)
            if k.ndim != 2 or k.shape[0] == 0 or not np.all(np.isfinite(k)):
                raise ValueError(f"keys_by_task[{task!r}]: expected a non-empty finite [N, F] array, got {k.shape}")
            if c.ndim != 3 or c.shape[0] != k.shape[0] or 0 in c.shape or not np.all(np.isfinite(c)):
                raise ValueError(f"following_chunks_by_task[{task!r}]: expected finite [{k.shape[0]}, L, Da], "
                                 f"got {c.shape}")
            widths.add((k.shape[1], c.shape[2]))
            keys[task] = _normalize(k, f"keys_by_task[{task!r}]").astype(np.float32)
            chunks[task] = c
        if len(widths) != 1:
            raise ValueError(f"keys_by_task: expected one feature width and action width for all tasks, got {widths}")
        return cls(keys, chunks, top_k)

    @property
    def tasks(self) -> list[str]:
        return sorted(self.keys)

    @property
    def max_length(self) -> int:
        return next(iter(self.chunks.values())).shape[1]

    def neighbours(self, task: str, feature, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Indices and cosine similarities of the k most similar stored frames (exact search, ties to the
        lower index), best first."""
        if task not in self.keys:
            raise ValueError(f"task: expected one of {self.tasks}, got {task!r}")
        bank = self.keys[task]
        q = np.asarray(feature, dtype=np.float64)
        if q.shape != (bank.shape[1],) or not np.all(np.isfinite(q)):
            raise ValueError(f"feature: expected a finite [{bank.shape[1]}] vector, got shape {q.shape}")
        q = _normalize(q, "feature")
        sims = bank.astype(np.float64) @ q
        k = min(self.top_k if k is None else k, bank.shape[0])
        order = np.lexsort((np.arange(sims.shape[0]), -sims))[:k]
        return order, sims[order]

    def top_chunks(self, task: str, feature, chunk_length: int) -> np.ndarray:
        """The first `chunk_length` actions of the top-k following chunks: [k, chunk_length, Da]."""
        if isinstance(chunk_length, bool) or not isinstance(chunk_length, (int, np.integer)) \
                or not 1 <= chunk_length <= self.max_length:
            raise ValueError(f"chunk_length: expected an integer in 1..{self.max_length}, got {chunk_length!r}")
        idx, _ = self.neighbours(task, feature)
        return self.chunks[task][idx, :chunk_length]

    def query(self, task: str, feature, chunk_length: int) -> np.ndarray:
        """Plain average of the top-k following chunks (gripper not binarized): [chunk_length, Da]."""
        return self.top_chunks(task, feature, chunk_length).astype(np.float64).mean(axis=0).astype(np.float32)

    def to_arrays(self) -> tuple[dict[str, np.ndarray], dict]:
        """Plain arrays (for safetensors) and JSON-able metadata; tasks referenced by index."""
        arrays = {}
        for i, task in enumerate(self.tasks):
            arrays[f"keys.{i}"] = np.ascontiguousarray(self.keys[task])
            arrays[f"chunks.{i}"] = np.ascontiguousarray(self.chunks[task])
        return arrays, {"format": FORMAT, "top_k": self.top_k, "tasks": self.tasks}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], meta: Mapping) -> "RTCache":
        if meta.get("format") != FORMAT or not isinstance(meta.get("tasks"), list):
            raise ValueError(f"meta: expected format {FORMAT!r} with a task list, got {meta.get('format')!r}")
        try:
            keys = {t: arrays[f"keys.{i}"] for i, t in enumerate(meta["tasks"])}
            chunks = {t: arrays[f"chunks.{i}"] for i, t in enumerate(meta["tasks"])}
        except KeyError as exc:
            raise ValueError(f"arrays: missing {exc.args[0]!r}") from None
        return cls.build(keys, chunks, int(meta.get("top_k", TOP_K)))


class RTCacheController:
    """Closed-loop standalone RT-Cache: every decision (the first included) is a retrieval, source 'L'.
    featurize(obs) -> [F] primary-camera feature (the same frozen encoder as the memory keys).
    The top-k chunks are combined as ULAP's ensemble members are (module docstring): clipped to
    [action_low, action_high], averaged, gripper dims binarized."""

    def __init__(self, cache: RTCache, chunk_length: int, featurize: Callable[[dict], np.ndarray],
                 task_key: str = "task", action_low=-1.0, action_high=1.0, gripper_dims=(-1,),
                 gripper_bounds=(-1.0, 1.0)):
        """gripper_bounds: (low, high) the gripper dims binarize to (the layout's bounds)."""
        self.cache, self.chunk_length, self.featurize, self.task_key = cache, chunk_length, featurize, task_key
        self.low, self.high = np.asarray(action_low, np.float32), np.asarray(action_high, np.float32)
        self.gripper_dims, self.gripper_bounds = tuple(gripper_dims), gripper_bounds
        self.stats = {"decisions": 0, "vla_calls": 0, "local_calls": 0}

    def reset(self, task: str, seed: int) -> None:
        self.stats = {"decisions": 0, "vla_calls": 0, "local_calls": 0}

    @property
    def counters(self) -> dict:
        return dict(self.stats)

    def needs_images(self, decision: int) -> bool:
        return True  # every retrieval encodes the current primary-camera image

    def decide(self, decision: int, obs: dict, history=None) -> tuple[np.ndarray, str]:
        if self.task_key not in obs:
            raise ValueError(f"obs: expected key {self.task_key!r} (task id) for RT-Cache retrieval")
        top = self.cache.top_chunks(str(obs[self.task_key]), self.featurize(obs), self.chunk_length)
        chunk = combine_chunks(top, self.low, self.high, self.gripper_dims,   # binarize=True, as ULAP's ensemble
                               gripper_bounds=self.gripper_bounds)
        self.stats["decisions"] += 1
        self.stats["local_calls"] += 1
        return chunk, "L"
