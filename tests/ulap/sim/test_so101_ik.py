"""The SO-101 control step with IK on scratch kinematics (ulap/sim/so101_ik.py) is the shipped step, bit
for bit: two envs, one each, stepped side by side through disturbed teacher episodes."""
import numpy as np
import pytest

from ulap.policies.benchmark_teachers import make_teacher
from ulap.sim.disturbances import Disturbances
from ulap.sim.registry import get_benchmark
from ulap.sim.so101_env import SO101Env

FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "site_xpos", "sensordata")


def _pair():
    info = get_benchmark("so101").task("pick_place")
    noise = Disturbances(pushes=1, push_distance=0.02, action_noise=0.02)
    return (SO101Env(info, 64, disturbances=noise, fast_ik=False), SO101Env(info, 64, disturbances=noise))


@pytest.mark.parametrize("seed", [3, 11])
def test_fast_step_is_the_shipped_step(seed):
    shipped, fast = _pair()
    assert fast._env.apply_action != shipped._env.apply_action      # the fast step is installed on one only
    for env in (shipped, fast):
        env.reset(seed=seed, placement="id")
    teachers = [make_teacher(env, 16) for env in (shipped, fast)]
    for t in teachers:
        t.reset("pick_place", seed)
    rng = np.random.default_rng(seed)
    steps = 0
    for _ in range(8):
        chunks = [t.act(env.observe(images=False)) for t, env in zip(teachers, (shipped, fast))]
        np.testing.assert_array_equal(chunks[0], chunks[1])
        for action in chunks[0]:
            # off-plan actions as another policy would send, so the IK leaves the teacher's path
            action = action + np.r_[rng.normal(0, 0.05, 3), 0.0].astype(np.float32)
            for env in (shipped, fast):
                env.step(action)
            steps += 1
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(shipped.data, f), getattr(fast.data, f), err_msg=f"{f} at step {steps}")
        np.testing.assert_array_equal(shipped.observe(images=False)["state"], fast.observe(images=False)["state"])
    assert steps == 128


def test_zero_actions_after_motion_hold_the_pose():
    """A branch the teacher rarely takes: a zero action after motion locks the target to the
    current grasp point, as the shipped step does."""
    shipped, fast = _pair()
    for env in (shipped, fast):
        env.reset(seed=5, placement="id")
    for action in [np.array([1, 0, -1, 1], np.float32)] * 5 + [np.zeros(4, np.float32)] * 5:
        for env in (shipped, fast):
            env.step(action)
        np.testing.assert_array_equal(shipped.data.qpos, fast.data.qpos)
    np.testing.assert_array_equal(shipped._env._target_ee_pos, fast._env._target_ee_pos)
