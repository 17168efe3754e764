"""Chunk-boundary controllers (paper §3; App. D risk-aware scheduling) with fake policies."""
import time

import numpy as np

from ulap.control.conditions import Condition
from ulap.control.controllers import HybridController
from ulap.io.observation import IMAGE, STATE, WRIST_IMAGE
from ulap.policies.base import PolicyMetadata

H = 4
OBS = {IMAGE: np.zeros((4, 4, 3), np.uint8), WRIST_IMAGE: np.zeros((4, 4, 3), np.uint8),
       STATE: np.zeros(8, np.float32)}


class FakeVLA:
    metadata = PolicyMetadata("fake", H, needs_images=False)

    def reset(self, task, seed):
        pass

    def act(self, obs):
        return np.zeros((H, 7), np.float32)


class FakeLocal:
    """Counts forward passes; each takes `ms` milliseconds."""

    def __init__(self, ms=3.0):
        self.calls, self.ms = 0, ms

    def predict(self, images, state, history, task_index):
        self.calls += 1
        time.sleep(self.ms / 1000)
        return np.full((H, 7), 0.1, np.float32), np.ones((1, 256), np.float32)


class ListRisk:
    def __init__(self, scores):
        self.scores = list(scores)

    def risk(self, task, emb):
        return self.scores.pop(0)


def test_risk_evaluations_at_vla_decisions_are_counted_and_timed():
    """App. D: ULAP computes the risk embedding at every post-initial boundary. At a local decision that
    pass is the local call; at a VLA decision it is extra local-path work: risk_evals counts it and
    risk_ms times it, so the cost model can price it (App. B cost model, local-path invocations)."""
    scores = [0.9, 0.1, 0.95, 0.2, 0.1, 0.99, 0.3, 0.1, 0.1]
    local, vla = FakeLocal(), FakeVLA()
    ctrl = HybridController(vla, local, Condition("risk_rho0.5", "risk", "credit", H, "0.5", 1), 0,
                            ListRisk(scores), "lift")
    sched = "".join(ctrl.decide(d, OBS, np.zeros((H, 7), np.float32))[1] for d in range(len(scores) + 1))
    post_v = sched[1:].count("V")
    assert local.calls == len(scores) == len(ctrl.risks)            # one ULAP pass per post-initial boundary
    assert ctrl.risk_evals == post_v > 0 and len(ctrl.risk_ms) == post_v
    assert len(ctrl.local_ms) == sched.count("L") and len(ctrl.vla_ms) == sched.count("V")
    # the pass that produced a local chunk is timed as that local call (it ran before the decision)
    assert min(ctrl.local_ms) >= local.ms and min(ctrl.risk_ms) >= local.ms


def test_fixed_schedule_has_no_risk_evaluations():
    local = FakeLocal(ms=0.0)
    ctrl = HybridController(FakeVLA(), local, Condition("single_rho0.5", "single", "fixed", H, "0.5", 1), 0)
    sched = "".join(ctrl.decide(d, OBS, np.zeros((H, 7), np.float32))[1] for d in range(8))
    assert ctrl.risk_evals == 0 and ctrl.risk_ms == [] and local.calls == sched.count("L")
