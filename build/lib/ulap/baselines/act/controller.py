"""ACT as the local branch under ULAP's fixed scheduler (paper App. B: "ACT replaces the local branch under
the same fixed scheduler at fractions 0.2/0.5/0.8/0.9/1.0 ... Even at 1.0, the initial query uses the VLA").

At an 'L' decision the current front and wrist views go through the `encode` stage's frozen encoder (the
same float16 rounding as the cached training features), ACT predicts H actions with z = 0, and the chunk is
post-processed as ULAP's (ulap.predictor.ensemble.combine_chunks with one member: clipped to the action
bounds, the evaluator's gripper binarization). Counting as HybridController: vla_calls = VLA chunks,
local_calls = ACT queries.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ulap.baselines.act.train import ACTPolicy
from ulap.control.schedulers import FixedScheduler
from ulap.io.observation import IMAGE, STATE, WRIST_IMAGE
from ulap.policies.base import check_chunk
from ulap.predictor.ensemble import combine_chunks


def view_featurizer(encoder) -> Callable[[dict], np.ndarray]:
    """obs -> [V, C, g, g] float32 features of the current views (primary, wrist), rounded to float16 as on disk."""
    def featurize(obs: dict) -> np.ndarray:
        views = np.stack([np.asarray(obs[IMAGE]), np.asarray(obs[WRIST_IMAGE])])
        return np.asarray(encoder.encode(views), np.float32).astype(np.float16).astype(np.float32)
    return featurize


class ACTController:
    def __init__(self, vla, policy: ACTPolicy, featurize: Callable[[dict], np.ndarray], rho: str, task_index: int,
                 action_low, action_high, gripper_dims=(-1,), gripper_bounds=(-1.0, 1.0)):
        self.vla, self.policy, self.featurize, self.task_index = vla, policy, featurize, int(task_index)
        self.sched = FixedScheduler(rho)
        self.low, self.high = np.asarray(action_low, np.float32), np.asarray(action_high, np.float32)
        self.gripper_dims, self.gripper_bounds = tuple(gripper_dims), gripper_bounds
        self._planned: tuple[int, str] | None = None
        self.stats = {"decisions": 0, "vla_calls": 0, "local_calls": 0}

    @property
    def counters(self) -> dict:
        return dict(self.stats)

    def planned_source(self, decision: int) -> str:
        if self._planned is None or self._planned[0] != decision:
            self._planned = (decision, self.sched.next())
        return self._planned[1]

    def needs_images(self, decision: int) -> bool:
        return self.planned_source(decision) == "L" or bool(self.vla.metadata.needs_images)

    def local_chunk(self, obs: dict) -> np.ndarray:
        raw = self.policy.predict(self.featurize(obs), obs[STATE], self.task_index)
        return combine_chunks(raw[None], self.low, self.high, self.gripper_dims, gripper_bounds=self.gripper_bounds)

    def decide(self, decision: int, obs: dict, history=None) -> tuple[np.ndarray, str]:
        source = self.planned_source(decision)
        self._planned = None
        self.stats["decisions"] += 1
        if source == "L":
            self.stats["local_calls"] += 1
            return self.local_chunk(obs).astype(np.float32), "L"
        self.stats["vla_calls"] += 1
        return check_chunk(self.vla.act(obs), self.vla.metadata, self.vla.metadata.name), "V"
