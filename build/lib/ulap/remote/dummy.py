"""A tiny deterministic Policy for protocol tests and benchmarks (no simulator, no model).

The chunk depends on the observation's state, the images' checksums, the prompt and the
(task, seed) of the last reset, so a round trip that corrupts any of them is caught.
Test hooks (observation keys, never used by real policies): `delay_s` sleeps before answering,
`raise` makes act fail with that message.
"""
from __future__ import annotations

import hashlib
import time

import numpy as np

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, WRIST_IMAGE
from ulap.policies.base import PolicyMetadata


class DummyPolicy:
    def __init__(self, chunk_length: int = 8, action_dim: int = 7, require_reset: bool = True):
        self.metadata = PolicyMetadata(name="dummy", chunk_length=chunk_length,
                                       action_dim=action_dim,
                                       action_low=(-1.0,) * action_dim,
                                       action_high=(1.0,) * action_dim)
        self.require_reset = require_reset
        self.episode: tuple[str, int] | None = None
        self.calls = 0

    def reset(self, task: str, seed: int) -> None:
        self.episode = (str(task), int(seed))
        self.calls = 0

    def act(self, observation: dict) -> np.ndarray:
        if self.require_reset and self.episode is None:
            raise RuntimeError("DummyPolicy.act called before reset")
        if "delay_s" in observation:
            time.sleep(float(observation["delay_s"]))
        if "raise" in observation:
            raise ValueError(str(observation["raise"]))
        self.calls += 1
        return expected_chunk(observation, self.episode, self.calls, self.metadata)


def expected_chunk(observation: dict, episode, call: int, meta: PolicyMetadata) -> np.ndarray:
    """The chunk DummyPolicy returns for this observation (for tests to compare against)."""
    h = hashlib.sha256(repr(episode).encode())
    h.update(str(observation.get(PROMPT, "")).encode())
    for key in (IMAGE, WRIST_IMAGE):
        if key in observation:
            h.update(np.ascontiguousarray(observation[key]).tobytes())
    for name, arr in sorted((observation.get(PRIVILEGED) or {}).items()):
        h.update(name.encode() + np.ascontiguousarray(arr).tobytes())
    rng = np.random.default_rng(int.from_bytes(h.digest()[:8], "little") + call)
    chunk = rng.uniform(-0.5, 0.5, size=(meta.chunk_length, meta.action_dim))
    state = np.asarray(observation.get(STATE, np.zeros(1)), dtype=np.float64).ravel()
    chunk[:, 0] += 0.01 * np.tanh(state.sum())
    return chunk.astype(np.float32)


def make_dummy(chunk_length: int | None = None, **_ignored) -> DummyPolicy:
    """Factory for `ulap serve --policy ulap.remote.dummy:make_dummy`."""
    return DummyPolicy(chunk_length=chunk_length or 8)
