"""Scripted teachers: chunk contract, per-episode randomness, success, staleness on the dynamic task."""
import numpy as np
import pytest

from ulap.control.rollout import PolicyController, run_episode
from ulap.policies.base import Policy
from ulap.policies.registry import make_policy, policy_names
from ulap.policies.robosuite_teacher import Teacher
from ulap.sim.robosuite_env import SimEnv

SIZE = 64


def _episode(env, task, seed, H=16, E=None, delay=0):
    env.reset(seed)
    pol = Teacher(H)
    pol.reset(task, seed)
    return run_episode(env, PolicyController(pol), max_steps=env.spec.max_steps, exec_horizon=E or H,
                       vla_delay_steps=delay)


@pytest.fixture(scope="module")
def envs():
    made = {t: SimEnv(t, SIZE) for t in ("lift", "stack", "pick_place_can", "lift_moving")}
    yield made
    for e in made.values():
        e.close()


@pytest.mark.parametrize("H", [16, 24, 32])
def test_chunk_contract(envs, H):
    pol = make_policy("teacher", chunk_length=H)
    assert isinstance(pol, Policy) and not pol.metadata.needs_images and pol.metadata.chunk_length == H
    obs = envs["stack"].reset(1)
    pol.reset("stack", 1)
    chunk = pol.act(obs)
    assert chunk.shape == (H, 7) and chunk.dtype == np.float32
    assert np.all(np.abs(chunk) <= 1.0) and np.all(np.isin(chunk[:, 6], [-1.0, 1.0]))
    assert np.array_equal(chunk, pol.act(obs))  # pure function of the observation and episode


def test_per_episode_randomness_from_seed(envs):
    obs = envs["lift"].reset(3)
    a, b, c = Teacher(16), Teacher(16), Teacher(16)
    a.reset("lift", 3)
    b.reset("lift", 3)
    c.reset("lift", 4)
    assert np.array_equal(a.act(obs), b.act(obs))
    assert not np.array_equal(a.act(obs), c.act(obs))
    assert a.params.hover != c.params.hover


def test_bad_inputs():
    with pytest.raises(ValueError, match="chunk_length must be a positive integer"):
        Teacher(0)
    with pytest.raises(RuntimeError, match="reset"):
        Teacher(16).act({})
    with pytest.raises(ValueError, match="did you mean 'lift'"):
        Teacher(16).reset("lifft", 0)


def test_registry():
    assert "teacher" in policy_names()
    with pytest.raises(ValueError, match=r"unknown policy 'techer' \(did you mean 'teacher'\?\)"):
        make_policy("techer")
    with pytest.raises(ValueError, match="bad arguments"):
        make_policy("teacher", horizon=3)


@pytest.mark.parametrize("task", ["lift", "stack", "pick_place_can"])
def test_teacher_succeeds(envs, task):
    r = _episode(envs[task], task, 1000)
    assert r.success and r.steps < envs[task].spec.max_steps
    assert r.schedule == "V" * r.decisions and r.vla_calls == r.decisions


@pytest.mark.slow
@pytest.mark.parametrize("task", ["lift", "stack", "pick_place_can"])
def test_teacher_success_rate(envs, task):
    wins = sum(_episode(envs[task], task, 2000 + i).success for i in range(10))
    assert wins >= 9, f"{task}: {wins}/10"


@pytest.mark.slow
def test_longer_chunks_still_work(envs):
    assert sum(_episode(envs["stack"], "stack", 3000 + i, H=32).success for i in range(4)) >= 3


@pytest.mark.slow
def test_stale_chunks_hurt_on_dynamic_task(envs):
    """§4.5: on the sliding-cube task a 3-step VLA delay lowers success; fresh chunks succeed."""
    env = envs["lift_moving"]
    fresh = sum(_episode(env, "lift_moving", 4000 + i, H=16, E=8).success for i in range(10))
    stale = sum(_episode(env, "lift_moving", 4000 + i, H=16, E=8, delay=3).success for i in range(10))
    assert fresh >= 9 and stale <= fresh - 2, (fresh, stale)
