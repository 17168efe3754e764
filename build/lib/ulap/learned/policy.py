"""The learned base behind the Policy interface (ulap/policies/base.py), as a remote VLA is.

`act(observation)` reads at most four keys, what a VLA receives: the primary and wrist views
(IMAGE, WRIST_IMAGE), the proprioception (STATE) and the task (TASK, a task id the base was trained
on; it stands in for the instruction; without it, the task of the episode's reset). It never reads PRIVILEGED simulator state
(tests/ulap/learned/test_policy.py hands it an observation that fails on any other key). The views go
through the frozen encoder the training features came from, rounded to float16 as on disk; the base
predicts its full chunk (an ACT-style base with z = 0, paper App. B) and returns the first `chunk_length` rows, clipped to the
action bounds with the gripper binarized as ULAP's chunks are (ulap.predictor.ensemble.combine_chunks).
"""
from __future__ import annotations

import numpy as np
import torch

from ulap.baselines.act.controller import view_featurizer
from ulap.io.observation import IMAGE, STATE, TASK, WRIST_IMAGE
from ulap.learned.config import BaseError
from ulap.learned.train import BaseCheckpoint, inference_net
from ulap.policies.base import PolicyMetadata
from ulap.predictor.ensemble import combine_chunks

OBSERVED = (IMAGE, WRIST_IMAGE, STATE, TASK)   # everything act() may read
REQUIRED = OBSERVED[:3]                         # TASK may come from reset instead


class LearnedBasePolicy:
    """Policy: reset(task, seed) then act(obs) -> float32 [chunk_length, Da]."""

    def __init__(self, checkpoint: BaseCheckpoint, encoder, chunk_length: int, layout, threads: int = 1,
                 name: str = "learned_base"):
        if isinstance(chunk_length, bool) or not isinstance(chunk_length, (int, np.integer)) or \
                not 1 <= chunk_length <= checkpoint.chunk:
            raise BaseError(f"{checkpoint.directory}: chunk_length {chunk_length!r} outside [1, {checkpoint.chunk}] "
                            f"(the base generates {checkpoint.chunk} actions per call)")
        self.checkpoint, self.layout, self.threads = checkpoint, layout, int(threads)
        self.net = inference_net(checkpoint.trained, threads=threads)
        self.featurize = view_featurizer(encoder)
        self.tasks = {t: i for i, t in enumerate(checkpoint.tasks)}
        self.metadata = PolicyMetadata(name=name, chunk_length=int(chunk_length), action_dim=int(layout.dim),
                                       action_low=tuple(layout.low), action_high=tuple(layout.high),
                                       needs_images=True,
                                       extra={"generated": checkpoint.chunk, "parameters": checkpoint.parameters(),
                                              "architecture": checkpoint.trained.architecture})
        self.task: str | None = None

    def reset(self, task: str, seed: int) -> None:
        if task not in self.tasks:
            raise BaseError(f"{self.checkpoint.directory}: task {task!r} not trained on (tasks: "
                            f"{', '.join(self.tasks)})")
        self.task = task

    def full_chunk(self, observation) -> np.ndarray:
        """All `checkpoint.chunk` generated actions, post-processed (clipped, gripper binarized)."""
        if self.task is None:
            raise RuntimeError("learned base: call reset(task, seed) before act")
        missing = [k for k in REQUIRED if k not in observation]
        if missing:
            raise BaseError(f"learned base: observation lacks {missing} (expected {', '.join(REQUIRED)})")
        # the task comes with the observation (ours) or from the episode's reset (an openpi client sends
        # only the views, the state and the prompt, which the server resolves to the task at reset)
        task = observation[TASK] if TASK in observation else self.task
        if task != self.task:
            raise BaseError(f"learned base: observation of task {task!r}, episode reset for {self.task!r}")
        views = {IMAGE: observation[IMAGE], WRIST_IMAGE: observation[WRIST_IMAGE]}
        # torch's CPU results depend on the intra-op thread count: the encoder runs at the network's
        # `threads` too, so the first call of a process (or a server thread) gives the same numbers as the rest
        if torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        raw = self.net.predict(self.featurize(views), np.asarray(observation[STATE], np.float32), self.tasks[task])
        low, high = np.asarray(self.layout.low, np.float32), np.asarray(self.layout.high, np.float32)
        return combine_chunks(raw[None], low, high, tuple(self.layout.gripper),
                              gripper_bounds=(low, high)).astype(np.float32)

    def act(self, observation) -> np.ndarray:
        return self.full_chunk(observation)[:self.metadata.chunk_length]
