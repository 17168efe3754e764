"""Seeded, benchmark-independent disturbances (ulap/sim/disturbances.py) through the backends' hooks."""
import hashlib

import numpy as np
import pytest

from ulap.sim.registry import get_benchmark
from ulap.sim.disturbances import DisturbanceRun, Disturbances

SIZE = 64
MIXED = Disturbances(pushes=2, push_window=(3, 12), drift_speed=0.03, action_noise=0.2)


def _hash(env, seed, n=25):
    env.reset(seed)
    h = hashlib.sha256(env.get_state().tobytes())
    for _ in range(n):
        env.step(np.zeros(env.action.dim) + np.asarray(env.action.high) * 0.1)
        h.update(env.get_state().tobytes())
    return h.hexdigest(), env.disturbance_events


def test_settings_checked_and_round_trip():
    assert not Disturbances().enabled and MIXED.enabled
    assert Disturbances.from_dict(MIXED.to_dict()) == MIXED
    with pytest.raises(ValueError, match=r"^disturbances: unknown setting\(s\) push_speed; valid: action_noise"):
        Disturbances.from_dict({"push_speed": 1.0})
    with pytest.raises(ValueError, match="pushes must be a non-negative integer"):
        Disturbances(pushes=-1)
    with pytest.raises(ValueError, match="push_window"):
        Disturbances(pushes=5, push_window=(0, 3))


def test_draws_depend_on_seed_and_salt_only():
    from ulap.sim.metaworld_env import ACTION
    a = DisturbanceRun(MIXED, 7, 0.05, ACTION)
    b = DisturbanceRun(MIXED, 7, 0.05, ACTION)
    c = DisturbanceRun(Disturbances(**{**MIXED.to_dict(), "push_window": (3, 12), "salt": 1}), 7, 0.05, ACTION)
    assert a.push_starts == b.push_starts and a.heading == b.heading
    assert (a.push_starts, a.heading) != (c.push_starts, c.heading)
    assert all(3 <= s < 12 for s in a.push_starts) and len(set(a.push_starts)) == 2


@pytest.mark.slow
def test_off_leaves_robosuite_unchanged():
    """With disturbances off the adapter is SimEnv itself: same states as a bare SimEnv."""
    from ulap.sim.robosuite_env import SimEnv
    env = get_benchmark("robosuite").make_env("lift", SIZE, disturbances=Disturbances())
    assert env.disturbances is None
    ours, events = _hash(env, 3)
    env.close()
    bare = SimEnv("lift", SIZE)
    bare.reset(3)
    h = hashlib.sha256(bare.get_state().tobytes())
    for _ in range(25):
        bare.step(np.full(7, 0.1))
        h.update(bare.get_state().tobytes())
    bare.close()
    assert ours == h.hexdigest() and events == []


@pytest.mark.slow
@pytest.mark.parametrize("bench,task", [("robosuite", "lift"), ("metaworld", "pick-place-v3"),
                                        ("so101", "pick_place")])
def test_seeded_determinism_on_every_backend(bench, task):
    env = get_benchmark(bench).make_env(task, SIZE, disturbances=MIXED)
    plain = get_benchmark(bench).make_env(task, SIZE)
    first, ev1 = _hash(env, 5)
    again, ev2 = _hash(env, 5)
    other, _ = _hash(env, 6)
    assert first == again and ev1 == ev2 and [e["kind"] for e in ev1].count("push") == 2
    assert other != first
    assert _hash(plain, 5)[0] != first  # the disturbances did something
    env.close()
    plain.close()


@pytest.mark.slow
def test_push_moves_the_object_by_its_distance():
    cfg = Disturbances(pushes=1, push_window=(5, 6), push_distance=0.05, push_time=0.3)
    env = get_benchmark("so101").make_env("pick_place", SIZE, disturbances=cfg)
    env.reset(0)
    for _ in range(5):
        env.step(np.array([0, 0, 0, 1.0]))
    p0 = env.object_position()
    for _ in range(6):
        env.step(np.array([0, 0, 0, 1.0]))
    moved = env.object_position() - p0
    assert 0.04 < np.linalg.norm(moved[:2]) < 0.06 and abs(moved[2]) < 0.005
    h = env.disturbance_events[0]["heading"]
    assert np.dot(moved[:2] / np.linalg.norm(moved[:2]), [np.cos(h), np.sin(h)]) > 0.95
    env.close()
