"""The one interface every base policy implements: scripted teachers, remote VLAs, ULAP.

A policy is called at a chunk boundary and returns H actions that are executed open loop,
like a VLA (paper §3). Observations are plain dicts of numpy arrays and strings.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class PolicyMetadata:
    name: str
    chunk_length: int                      # H: actions returned per call
    action_dim: int = 7
    action_low: tuple[float, ...] = (-1.0,) * 7
    action_high: tuple[float, ...] = (1.0,) * 7
    needs_images: bool = True              # False for privileged-state teachers (saves rendering)
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "name": self.name, "chunk_length": self.chunk_length, "action_dim": self.action_dim,
            "action_low": list(self.action_low), "action_high": list(self.action_high),
            "needs_images": self.needs_images, **({"extra": self.extra} if self.extra else {}),
        }


@runtime_checkable
class Policy(Protocol):
    metadata: PolicyMetadata

    def reset(self, task: str, seed: int) -> None:
        """Start an episode of `task`; all per-episode randomness derives from `seed`."""

    def act(self, observation: dict) -> np.ndarray:
        """Return a float32 chunk [chunk_length, action_dim] within the action bounds."""


def check_chunk(chunk: np.ndarray, meta: PolicyMetadata, where: str) -> np.ndarray:
    """Shape/dtype/bounds check at the policy boundary (openpi style); one-line ValueError otherwise."""
    arr = np.asarray(chunk)
    want = (meta.chunk_length, meta.action_dim)
    if arr.ndim != 2 or arr.shape[1] != meta.action_dim or arr.shape[0] < 1:
        raise ValueError(f"{where}: actions have shape {arr.shape}, expected {want}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{where}: actions have dtype {arr.dtype}, expected a float dtype")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: actions contain NaN or inf")
    low, high = np.asarray(meta.action_low, np.float32), np.asarray(meta.action_high, np.float32)
    return np.clip(arr.astype(np.float32), low, high)
