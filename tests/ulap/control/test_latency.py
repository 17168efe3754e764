"""Latency-aware execution as the paper states it (§4.5, App. "LIBERO-Safety x pi0.5"): the VLA request
leaves k steps before the current interval ends with that step's observation, the current chunk keeps
executing meanwhile, the reply's elapsed prefix is skipped, local decisions have zero delay."""
import numpy as np
import pytest

from ulap.control.conditions import Condition, latency_conditions
from ulap.control.controllers import HybridController
from ulap.control.rollout import run_episode
from ulap.io.observation import IMAGE, PROMPT, STATE, TASK, WRIST_IMAGE
from ulap.policies.base import PolicyMetadata


class Clock:
    """The observation is the step count, so a controller's call shows which step it saw."""

    def __init__(self):
        self.t = 0

    def get_state(self):
        return np.array([self.t], np.float64)

    def observe(self, images):
        obs = {STATE: np.full(8, self.t, np.float32), TASK: "toy", PROMPT: "toy"}
        if images:
            obs[IMAGE] = np.zeros((8, 8, 3), np.uint8)
            obs[WRIST_IMAGE] = np.zeros((8, 8, 3), np.uint8)
        return obs

    def step(self, action):
        self.t += 1

    def success(self):
        return False


class Script:
    """Decision d returns rows [100 d + j, 1, 0, 0, 0, 0, 0.5] (j = row) from `sources` (cycled)."""

    def __init__(self, sources, length=10, ahead=True):
        self.sources, self.length = sources, length
        self.calls = []   # (decision, observed step, history column 0)
        if not ahead:
            self.planned_source = None

    def planned_source(self, decision):
        return self.sources[decision % len(self.sources)]

    def needs_images(self, decision):
        return False

    def decide(self, decision, obs, history):
        self.calls.append((decision, int(obs[STATE][0]), history[:, 0].tolist()))
        chunk = np.zeros((self.length, 7), np.float32)
        chunk[:, 0] = 100 * decision + np.arange(self.length)
        chunk[:, 1], chunk[:, 6] = 1.0, 0.5
        return chunk, self.sources[decision % len(self.sources)]


def _run(sources, steps, **kw):
    ctl = Script(sources, **{k: kw.pop(k) for k in ("length",) if k in kw})
    args = {"exec_horizon": 5, "vla_delay_steps": 3, "history_length": 5, **kw}
    return run_episode(Clock(), ctl, max_steps=steps, **args), ctl


def test_paper_timing_alternating_schedule():
    # the paper's numbers: ten generated, five executed, three steps of VLA delay, rho = 0.5
    r, ctl = _run("VL", 23)
    # d0 V: issued at 0, held 3 steps, rows 3..7.  d1 L at 8 (no delay): rows 0..4.  d2 V: issued at
    # 10 = 13 - 3 on step 10's observation, d1's rows 2..4 run meanwhile, then rows 3..7 from 13.
    # d3 L at 18.  d4 V issued at 20 (still in flight at the end: a call was made).
    assert [c[1] for c in ctl.calls] == [0, 8, 10, 18, 20]          # the step each decision observed
    assert r.issued.tolist() == [0, 8, 10, 18, 20] and r.boundaries.tolist() == [0, 8, 13, 18]
    assert r.actions[:, 0].tolist() == ([0, 0, 0, 3, 4, 5, 6, 7] + [100, 101, 102, 103, 104]
                                        + [203, 204, 205, 206, 207] + [300, 301, 302, 303, 304])
    assert "".join(r.sources) == "HHHVVVVV" + "LLLLL" + "VVVVV" + "LLLLL"
    assert r.schedule == "VLVLV" and (r.vla_calls, r.local_calls, r.decisions) == (3, 2, 5)
    # the hold: zero motion, the gripper at the middle of robosuite's [-1, 1] (nothing executed yet)
    assert r.actions[:3].tolist() == [[0.0] * 7] * 3
    # local decisions: zero delay, the five previously executed actions, no hold and no padding
    assert ctl.calls[1][2] == [3, 4, 5, 6, 7] and ctl.calls[3][2] == [203, 204, 205, 206, 207]


def test_vla_only_continues_previous_chunk_during_delay():
    r, ctl = _run("V", 18)
    # d1 is issued at 5 (three steps before its boundary at 8): d0's rows 5..7 fill steps 5..7 and
    # d1's rows 3..7 start at 8; every interval after the first is exactly five steps
    assert [c[1] for c in ctl.calls] == [0, 5, 10, 15] and r.boundaries.tolist() == [0, 8, 13]
    assert r.actions[:, 0].tolist() == [0, 0, 0, 3, 4, 5, 6, 7, 103, 104, 105, 106, 107, 203, 204, 205, 206, 207]
    assert r.vla_calls == 4 and "".join(r.sources) == "HHH" + "V" * 15


def test_zero_delay_is_the_plain_loop():
    r, ctl = _run("VL", 15, vla_delay_steps=0)
    assert [c[1] for c in ctl.calls] == [0, 5, 10] == r.issued.tolist() == r.boundaries.tolist()
    assert r.actions[:, 0].tolist() == [0, 1, 2, 3, 4, 100, 101, 102, 103, 104, 200, 201, 202, 203, 204]
    assert "H" not in r.sources


def test_history_with_holds_or_padding_is_refused():
    # an 8-step history at the first local decision (step 8) would contain the three holds
    with pytest.raises(ValueError, match="local decision 1 at step 8 would see a history padded with holds"):
        _run("VL", 20, history_length=8)
    with pytest.raises(ValueError, match="padded with zeros"):
        _run("VL", 20, history_length=9)


@pytest.mark.parametrize("kw,match", [
    ({"length": 7}, r"shape \(7, 7\), expected \[>= 8, 7\] finite values \(3 elapsed \+ 5 executed\)"),
    ({"exec_horizon": None}, "vla_delay_steps > 0 needs a fixed exec_horizon"),
    ({"vla_delay_steps": 5}, r"vla_delay_steps \(5\) must be < exec_horizon \(5\)"),
])
def test_bad_latency_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        _run("VL", 20, **kw)


def test_schedule_must_be_known_ahead():
    with pytest.raises(ValueError, match="needs a controller with planned_source"):
        run_episode(Clock(), Script("VL", ahead=False), max_steps=10, exec_horizon=5, vla_delay_steps=3)

    class Late(Script):
        def planned_source(self, decision):
            return None if decision else "V"
    with pytest.raises(ValueError, match="planned source None"):
        run_episode(Clock(), Late("VL"), max_steps=10, exec_horizon=5, vla_delay_steps=3)


class ToyVLA:
    metadata = PolicyMetadata(name="toy", chunk_length=10, needs_images=False)

    def __init__(self):
        self.seen = []

    def act(self, obs):
        self.seen.append(int(obs[STATE][0]))
        chunk = np.zeros((10, 7), np.float32)
        chunk[:, 0] = np.arange(10) / 10
        return chunk


class ToyLocal:
    """Five actions; records the step and history it saw."""

    def __init__(self):
        self.seen = []

    def predict(self, images, state, history, task_index):
        assert len(images) == 2 and images[0].shape == (8, 8, 3)  # local decisions render the views
        self.seen.append((int(state[0]), np.asarray(history).shape))
        return np.full((5, 7), -0.5, np.float32), np.zeros((1, 256), np.float32)


def test_latency_conditions_through_the_hybrid_controller():
    """The fixed 50 % schedule (first decision VLA, then alternating) under the paper's timing."""
    lat = {"rho": "0.5", "delay_steps": 3, "exec_horizon": 5}
    vla_only, ulap = latency_conditions(lat, 2)
    assert (vla_only.name, ulap.name) == ("latency_vla_only_k3", "latency_ulap_rho0.5_k3")
    assert (ulap.exec_horizon, ulap.delay_steps, ulap.members, ulap.kind) == (5, 3, 2, "fixed")
    vla, local = ToyVLA(), ToyLocal()
    ctl = HybridController(vla, local, ulap, 0)
    r = run_episode(Clock(), ctl, max_steps=29, exec_horizon=5, vla_delay_steps=3, history_length=5)
    assert r.schedule == "VLVLVL" and vla.seen == [0, 10, 20] and [s for s, _ in local.seen] == [8, 18, 28]
    assert all(shape == (5, 7) for _, shape in local.seen)
    assert r.boundaries.tolist() == [0, 8, 13, 18, 23, 28] and len(ctl.vla_ms) == 3 and len(ctl.local_ms) == 3
    assert r.actions[13, 0] == pytest.approx(0.3) and r.actions[10, 0] == -0.5   # skipped prefix; delay = local rows
    plain = HybridController(ToyVLA(), ToyLocal(), Condition("v", "latency_vla_only", "vla_only", 5, delay_steps=3), 0)
    r = run_episode(Clock(), plain, max_steps=18, exec_horizon=5, vla_delay_steps=3, history_length=5)
    assert r.schedule == "VVVV" and plain.vla.seen == [0, 5, 10, 15]
