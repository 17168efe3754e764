"""SimEnv, rendering validity, determinism, initial-state sets and the overlap audit."""
import gc
import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, TASK, WRIST_IMAGE
from ulap.sim.robosuite_env import PhysicsSettings, SimEnv
from ulap.sim.initial_states import (
    audit_disjoint,
    derive_seed,
    env_from_record,
    make_initial_states,
    select,
)
from ulap.sim.render import RenderSettings
from ulap.sim.robosuite_tasks import task_spec, task_ids

REPO = Path(__file__).resolve().parents[3]
SIZE = 64


@pytest.fixture(scope="module")
def lift():
    env = SimEnv("lift", SIZE)
    yield env
    env.close()


def _actions(n=30, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, 7))


def test_task_registry_and_unknown_task():
    assert {"lift", "stack", "pick_place_can", "lift_moving"} <= set(task_ids())
    assert task_spec("lift_moving").disturbance is not None
    with pytest.raises(ValueError, match=r"unknown task 'lfit' \(did you mean 'lift'\?\); valid tasks: .*stack"):
        SimEnv("lfit")


@pytest.mark.parametrize("size", [16, 513, 64.0, True])
def test_camera_size_out_of_range(size):
    with pytest.raises(ValueError, match=r"camera_size: expected an integer in \[32, 512\]"):
        SimEnv("lift", size)


def test_physics_settings_checked():
    with pytest.raises(ValueError, match="multiple of timestep"):
        PhysicsSettings(timestep=0.003).substeps()


def test_observation_contract(lift):
    obs = lift.reset(3)
    assert IMAGE not in obs and WRIST_IMAGE not in obs  # rendering only when asked
    obs = lift.observe(images=True)
    assert obs[TASK] == "lift" and obs[PROMPT] == task_spec("lift").instruction
    assert obs[STATE].shape == (8,) and obs[STATE].dtype == np.float32
    np.testing.assert_allclose(obs[STATE][:3], obs[PRIVILEGED]["eef_pos"], atol=1e-6)
    assert abs(np.linalg.norm(obs[STATE][3:6]) - np.pi) < 0.3  # gripper points down: ~180 deg rotation
    for key in (IMAGE, WRIST_IMAGE):
        img = obs[key]
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
        assert img.std() > 10, f"{key} looks constant"
    # upright: the agentview camera sees the table (bright) in its lower half, the robot at the top
    assert obs[IMAGE][SIZE // 2:].mean() > obs[IMAGE][:SIZE // 8].mean()


def test_step_rejects_bad_actions(lift):
    lift.reset(0)
    with pytest.raises(ValueError, match="expected 7 finite values"):
        lift.step(np.zeros(6))
    with pytest.raises(ValueError, match="expected 7 finite values"):
        lift.step(np.full(7, np.nan))


def test_frames_stay_valid_after_another_context_is_freed(lift):
    lift.reset(11)
    ref = lift.render("agentview").copy()
    other = SimEnv("stack", SIZE)
    other.reset(0)
    other.render("agentview")
    other.close()
    del other
    gc.collect()
    again = lift.render("agentview")
    assert np.array_equal(again, ref), "frame changed after another GL context was freed"
    fresh = SimEnv("lift", SIZE)
    fresh.reset(11)
    assert np.abs(fresh.render("agentview").astype(int) - ref).max() <= 1
    fresh.close()


def test_fast_frames_match_robosuite_reference(lift):
    """Same state through robosuite's own renderer (MSAA, reflections): close, not garbage or flipped."""
    from robosuite.utils.binding_utils import MjRenderContextOffscreen
    lift.reset(4)
    ours = {c: lift.render(c).astype(float) for c in ("agentview", "robot0_eye_in_hand")}
    sim = lift._env.sim
    ctx = MjRenderContextOffscreen(sim, device_id=-1)
    ctx.vopt.geomgroup[0] = 0  # as robosuite's env does: collision geoms hidden
    for cam, img in ours.items():
        ref = sim.render(camera_name=cam, width=SIZE, height=SIZE)[::-1].astype(float)
        assert np.abs(ref - img).mean() < 6, cam
        assert np.abs(ref[::-1] - img).mean() > np.abs(ref - img).mean() + 5, f"{cam} flipped?"
    lift.render("agentview")  # ours rendered last; then robosuite frees its context carelessly
    sim._render_context_offscreen = None
    del ctx
    gc.collect()
    again = lift.render("agentview").astype(float)
    assert np.array_equal(again, ours["agentview"]), "a foreign context's free corrupted our frames"


def test_reset_depends_on_seed_only(lift):
    def run(env, seed):
        env.reset(seed)
        h = hashlib.sha256(env.get_state().tobytes())
        for a in _actions(25, seed):
            env.step(a)
            h.update(env.get_state().tobytes())
        h.update(env.render("robot0_eye_in_hand").tobytes())
        return h.hexdigest()
    first = run(lift, 5)
    assert run(lift, 6) != first
    assert run(lift, 5) == first
    fresh = SimEnv("lift", SIZE)
    assert run(fresh, 5) == first
    fresh.close()


_CHILD = """
import hashlib, sys, numpy as np
sys.path.insert(0, {repo!r})
from ulap.sim.robosuite_env import SimEnv
env = SimEnv("stack", 64); env.reset(9)
h = hashlib.sha256(env.get_state().tobytes())
for a in np.random.default_rng(1).uniform(-1, 1, (20, 7)):
    env.step(a); h.update(env.get_state().tobytes())
h.update(env.render("agentview").tobytes())
print(h.hexdigest())
"""


@pytest.mark.slow
def test_bit_identical_across_processes():
    env = SimEnv("stack", 64)
    env.reset(9)
    h = hashlib.sha256(env.get_state().tobytes())
    for a in np.random.default_rng(1).uniform(-1, 1, (20, 7)):
        env.step(a)
        h.update(env.get_state().tobytes())
    h.update(env.render("agentview").tobytes())
    env.close()
    out = subprocess.run([sys.executable, "-c", _CHILD.format(repo=str(REPO))], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == h.hexdigest()


def test_dynamic_variant_drifts():
    env = SimEnv("lift_moving", SIZE)
    env.reset(2)
    for _ in range(4):  # the cube is placed 1 cm above the table and drops first
        env.step(np.zeros(7))
    p0 = env.observe(False)[PRIVILEGED]["object_pos"].copy()
    for _ in range(20):
        env.step(np.zeros(7))
    p1 = env.observe(False)[PRIVILEGED]["object_pos"]
    assert 0.02 < np.linalg.norm(p1[:2] - p0[:2]) < 0.06  # 1 s at 0.05 m/s, heading turns
    assert abs(p1[2] - p0[2]) < 0.005  # slides, does not fly
    env.close()


def test_success_needs_hold(lift):
    lift.reset(0)
    assert not lift.success()


# ---- initial states -------------------------------------------------------------------------
def test_seeds_from_identity_not_order():
    a = make_initial_states("lift", "train", 4, base_seed=7)
    b = make_initial_states("lift", "train", 2, base_seed=7)
    assert [r["seed"] for r in a[:2]] == [r["seed"] for r in b]
    assert all(np.array_equal(x["state"], y["state"]) for x, y in zip(a, b))
    assert a[0]["seed"] == derive_seed("lift", "train", 0, 7) != derive_seed("lift", "eval", 0, 7)
    assert len({r["seed"] for r in a}) == 4
    r = a[1]
    assert r["id"] == "lift/train/0001" and r["state"].dtype == np.float64 and len(r["model_sha256"]) == 64


@pytest.mark.parametrize("kwargs,match", [
    ({"count": 0}, "count must be a positive integer"),
    ({"split": ""}, "split must be a non-empty name"),
    ({"split": None}, "split must be a non-empty name"),
    ({"task": "stak"}, "did you mean 'stack'"),
])
def test_initial_state_bad_inputs(kwargs, match):
    args = {"task": "lift", "split": "train", "count": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        make_initial_states(args["task"], args["split"], args["count"])


def test_select_missing_set():
    recs = make_initial_states("lift", "train", 1)
    assert select(recs, "lift", "train") == recs
    with pytest.raises(ValueError, match="no set lift/eval; available: lift/train"):
        select(recs, "lift", "eval")


def test_env_from_record_first_observation_bit_for_bit(lift):
    rec = make_initial_states("stack", "eval", 2, base_seed=3)[1]
    env_a, obs_a = env_from_record(rec, camera_size=SIZE)
    for a in _actions(10):  # use it for something else, then rebuild again
        env_a.step(a)
    env_b, obs_b = env_from_record(rec, camera_size=SIZE)
    for key in (STATE, IMAGE, WRIST_IMAGE):
        assert obs_a[key].dtype == obs_b[key].dtype and np.array_equal(obs_a[key], obs_b[key]), key
    assert np.array_equal(env_b.get_state(), rec["state"])
    env_a.close()
    env_b.close()
    bad = dict(rec, model_sha256="0" * 64)
    with pytest.raises(ValueError, match="model sha256"):
        env_from_record(bad, camera_size=SIZE)


def test_audit_disjoint_both_ways():
    train = make_initial_states("lift", "train", 6) + make_initial_states("stack", "train", 3)
    evals = make_initial_states("lift", "eval", 4) + make_initial_states("stack", "eval", 2)
    rep = audit_disjoint(train, evals)
    assert rep["ok"] and not rep["violations"]
    assert rep["tasks"]["lift"]["train"] == 6 and rep["tasks"]["lift"]["min_distance"] > 1e-4
    assert len(rep["tasks"]["stack"]["nearest"]) == 3
    # a manifest whose eval set is drawn like the train set overlaps completely
    overlap = audit_disjoint(train, make_initial_states("lift", "train", 2))
    assert not overlap["ok"]
    v = overlap["violations"][0]
    assert v == {"task": "lift", "train_id": "lift/train/0000", "eval_id": "lift/train/0000", "distance": 0.0}
    assert len(overlap["violations"]) == 2


def test_audit_tolerance_is_l_infinity():
    base = np.zeros(5)
    tr = [{"id": "t0", "task": "x", "state": base}]
    near = [{"id": "e0", "task": "x", "state": base + np.array([0, 5e-5, 0, 0, 0])}]
    far = [{"id": "e1", "task": "x", "state": base + np.array([1e-5, 2e-4, 0, 0, 0])}]
    assert audit_disjoint(tr, near)["violations"][0]["distance"] == pytest.approx(5e-5)
    r = audit_disjoint(tr, far)
    assert r["ok"] and r["tasks"]["x"]["min_distance"] == pytest.approx(2e-4)
    with pytest.raises(ValueError, match="unequal length"):
        audit_disjoint(tr + [{"id": "t1", "task": "x", "state": np.zeros(4)}], near)


def test_no_shadow_map_without_shadow_casting_lights(lift, monkeypatch):
    """robosuite's lights cast no shadow: the renderer allocates no shadow map and the frames are the
    same bytes as with MuJoCo's default 4096^2 map."""
    import ulap.sim.render as render

    lift.reset(5)
    model, data = lift._env.sim.model._model, lift._env.sim.data._data
    assert not render.casts_shadows(model)
    ours = render.CameraRenderer(model, SIZE)
    assert ours._con.shadowSize == 0
    frames = [ours.render(data, c) for c in ("agentview", "robot0_eye_in_hand")]
    monkeypatch.setattr(render, "casts_shadows", lambda m: True)
    model.vis.quality.shadowsize = 4096
    with_map = render.CameraRenderer(model, SIZE)
    assert with_map._con.shadowSize == 4096
    for cam, frame in zip(("agentview", "robot0_eye_in_hand"), frames):
        assert np.array_equal(with_map.render(data, cam), frame), cam
    with_map.close()
    ours.close()


def test_render_settings_default_vs_fast():
    assert RenderSettings.default().reflection and RenderSettings.default().offsamples is None
    fast = RenderSettings.fast()
    assert fast.offsamples == 0 and fast.buffer is None and not fast.reflection
