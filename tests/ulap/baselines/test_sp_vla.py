"""SP-VLA baseline (§4.2, App. B): ridge extrapolation, step limit, gates, closed-loop controller."""
import numpy as np
import pytest

from ulap.baselines.sp_vla import (
    PRESETS,
    SPVLAConfig,
    SPVLAController,
    extrapolate_action,
    gate,
    preset,
    ridge_extrapolate,
)
from ulap.policies.base import PolicyMetadata

LOW, HIGH = -np.ones(7), np.ones(7)


def closed_form(actions, lam):
    """Normal equations of a ~ w t + b with only w penalized, evaluated at t = n."""
    n = actions.shape[0]
    x = np.stack([np.arange(n, dtype=float), np.ones(n)], axis=1)
    theta = np.linalg.solve(x.T @ x + np.diag([lam, 0.0]), x.T @ actions)
    return np.array([n, 1.0]) @ theta


def test_ridge_matches_closed_form_on_random_histories():
    rng = np.random.default_rng(0)
    for lam in (1e-4, 0.5, 10.0):
        for _ in range(50):
            hist = rng.normal(size=(6, 7))
            assert np.allclose(ridge_extrapolate(hist, lam), closed_form(hist, lam), atol=1e-10)


def test_ridge_continues_a_line_and_shrinks_the_slope():
    line = np.outer(np.arange(6), [0.1, -0.2, 0.0]) + 0.3
    assert np.allclose(ridge_extrapolate(line, 0.0), 0.3 + 6 * np.array([0.1, -0.2, 0.0]))
    assert abs(ridge_extrapolate(line, 100.0)[0] - 0.3 - 0.25) < abs(0.6 + 0.3 - 0.3 - 0.25)  # toward the mean


def test_extrapolated_action_copies_gripper_and_limits_position_steps():
    hist = np.zeros((6, 7))
    hist[:, 0] = np.linspace(0.0, 0.5, 6)              # constant step 0.1: continued
    hist[:, 1] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.3]        # ridge gives 0.4667, more than the largest step 0.1
    hist[:, 3] = np.linspace(0.0, 0.25, 6)             # rotation extrapolated, not limited
    hist[:, 6] = [1, 1, 1, 1, 1, -1]                   # gripper copied from the last action
    assert ridge_extrapolate(hist, 1e-4)[1] == pytest.approx(0.2167 + 0.25, abs=1e-3)
    out = extrapolate_action(hist, PRESETS["official"], LOW, HIGH)
    assert out.dtype == np.float32 and out.shape == (7,)
    assert out[0] == pytest.approx(0.6, abs=1e-4)
    assert out[1] == pytest.approx(0.4, abs=1e-6)      # 0.3 + the buffer's largest step 0.1
    assert out[3] == pytest.approx(0.3, abs=1e-4)
    assert out[6] == -1.0
    fixed = extrapolate_action(hist, preset("official", max_pos_step=0.05), LOW, HIGH)
    assert fixed[0] == pytest.approx(0.55) and fixed[1] == pytest.approx(0.35)
    big = np.zeros((6, 7))
    big[:, 0] = np.linspace(0.75, 1.0, 6)              # would step to 1.05
    assert extrapolate_action(big, PRESETS["official"], LOW, HIGH)[0] == 1.0  # action bounds


def moving(n, speed=0.3, exact=None):
    acts = np.tile(np.array([speed, -speed, speed, 0, 0, 0, 1.0]), (n, 1))
    return acts, np.ones(n, bool) if exact is None else np.asarray(exact, bool)


def test_gates():
    cfg = PRESETS["official"]
    acts, exact = moving(6)
    assert gate(acts, exact, 0, cfg) is None
    assert gate(acts[:5], exact[:5], 0, cfg) == "warmup"
    assert gate(acts, [1, 1, 1, 0, 0, 0], 0, cfg) == "freshness"     # three exact among the last six
    assert gate(acts, [0, 0, 1, 1, 1, 1], 0, cfg) is None            # four is enough
    slow = acts.copy()
    slow[-1, :3] = 0.01                                              # speed 0.017 below v_min = 0.05
    assert gate(slow, exact, 0, cfg) == "motion"
    assert gate(slow, exact, 0, PRESETS["x8"]) is None               # 0.05 / 8 = 0.00625 <= 0.017
    one_axis = acts.copy()
    one_axis[-1, :3] = [0.3, 0.0, 0.0]                               # one axis still: speed 0.3 passes
    assert gate(one_axis, exact, 0, cfg) is None
    fast = acts.copy()
    fast[-1, :3] = [1.0, 0.2, 0.0]                                   # speed 1.02 above v_max = 1
    assert gate(fast, exact, 0, preset("official", v_max=1.0)) == "motion"
    assert gate(fast, exact, 0, preset("official", v_max=0.2, motion_scale=8.0)) is None
    x8 = PRESETS["x8"]
    assert gate(acts, np.zeros(6, bool), 3, x8) is None              # variants have no freshness gate
    assert gate(acts, np.zeros(6, bool), 4, x8) == "cap"
    assert gate(acts, np.zeros(6, bool), 7, PRESETS["x32"]) is None
    assert gate(acts, np.zeros(6, bool), 8, PRESETS["x32"]) == "cap"
    with pytest.raises(ValueError):
        SPVLAConfig(min_exact=7)


class LineVLA:
    """Fake VLA: constant-velocity chunks of seven actions."""

    def __init__(self, speed=0.3):
        self.metadata = PolicyMetadata(name="line", chunk_length=7)
        self.speed, self.calls = speed, 0

    def reset(self, task, seed):
        self.calls = 0

    def act(self, observation):
        self.calls += 1
        return np.tile(np.array([self.speed, -self.speed, self.speed, 0, 0, 0, 1.0], np.float32), (7, 1))


def run(controller, decisions):
    out = []
    for d in range(decisions):
        needs = controller.needs_images(d)
        chunk, source = controller.decide(d, {"task": "t"}, None)
        assert needs == (source == "V") and chunk.shape == ((7, 7) if source == "V" else (1, 7))
        out.append(source)
    return "".join(out)


def test_controller_official_and_aggressive_schedules():
    ctl = SPVLAController(LineVLA(), PRESETS["official"])
    ctl.reset("t", 0)
    # after 7 exact actions: 3 extrapolations keep >= 4 exact among the last 6, the 4th would not
    assert run(ctl, 9) == "VLLLVLLLV"
    c = ctl.counters
    assert c["vla_calls"] == 3 and c["local_calls"] == 6 and c["rejected_freshness"] == 2
    assert c["rejected_warmup"] == 1 and c["longest_local_run"] == 3 and c["exact_actions"] == 21
    ctl = SPVLAController(LineVLA(), PRESETS["x8"])
    ctl.reset("t", 0)
    assert run(ctl, 11) == "VLLLLVLLLLV" and ctl.counters["rejected_cap"] == 2
    ctl = SPVLAController(LineVLA(), PRESETS["x32"])
    ctl.reset("t", 0)
    assert run(ctl, 10) == "VLLLLLLLLV"
    slow = SPVLAController(LineVLA(speed=0.01), PRESETS["official"])
    slow.reset("t", 0)
    assert run(slow, 3) == "VVV" and slow.counters["rejected_motion"] == 2


def test_controller_extrapolates_the_executed_line():
    ctl = SPVLAController(LineVLA(), preset("x32", vla_steps=6))
    ctl.reset("t", 0)
    chunk, src = ctl.decide(0, {}, None)
    assert src == "V" and chunk.shape == (6, 7)
    chunk, src = ctl.decide(1, {}, None)
    assert src == "L" and np.allclose(chunk[0], [0.3, -0.3, 0.3, 0, 0, 0, 1.0], atol=1e-6)


# ---- calibration of the high-reduction variants (App. B: "calibrated on 160 successful training/validation
# trajectories disjoint from evaluation, then frozen")

def _trajectory(speeds, rng):
    """Executed actions whose translational speed ||a_xyz|| is exactly `speeds` (random directions)."""
    d = rng.normal(size=(len(speeds), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    acts = np.zeros((len(speeds), 7), np.float32)
    acts[:, :3] = d * np.asarray(speeds)[:, None]
    acts[:, 6] = 1.0
    return acts


def test_motion_band_is_the_quantiles_of_teacher_speeds():
    from ulap.baselines.sp_vla import CALIBRATION_QUANTILES, calibrate_motion_band

    rng = np.random.default_rng(0)
    trajs = [_trajectory(rng.uniform(0.0, 0.8, size=int(rng.integers(20, 60))), rng) for _ in range(12)]
    band = calibrate_motion_band(trajs)
    speeds = np.concatenate([np.linalg.norm(t[:, :3].astype(np.float64), axis=1) for t in trajs])
    lo, hi = np.quantile(speeds, CALIBRATION_QUANTILES)
    assert band["v_min"] == pytest.approx(lo, abs=1e-6) and band["v_max"] == pytest.approx(hi, abs=1e-6)
    assert band["trajectories"] == 12 and band["actions"] == len(speeds) and 0 < band["v_min"] < band["v_max"]
    with pytest.raises(ValueError, match="trajectories: expected at least one"):
        calibrate_motion_band([])


def _feature_episode(directory, eid, speeds, rng):
    from safetensors.numpy import save_file

    rel = eid.replace("/", "_") + ".safetensors"
    save_file({"actions": _trajectory(speeds, rng), "frame_steps": np.zeros(1, np.int64),
               "features": np.zeros((1, 2, 4, 2, 2), np.float16), "state": np.zeros((1, 8), np.float32)},
              str(directory / rel))
    return {"task": eid.split("/")[0], "init_id": eid, "file": rel}


def test_calibration_reads_only_training_validation_episodes_up_to_160(tmp_path):
    from ulap.baselines.conditions import calibrate_sp_vla
    from ulap.baselines.sp_vla import CALIBRATION_TRAJECTORIES

    rng = np.random.default_rng(1)
    rows, ids = [], []
    for task in ("lift", "stack"):
        for i in range(100):
            eid = f"{task}/train/{i:04d}"
            rows.append(_feature_episode(tmp_path, eid, np.full(10, 0.2 + 0.001 * i), rng))
            ids.append(eid)
    test_ids = [f"lift/train/{i:04d}" for i in range(90, 100)]       # held out (the test split)
    rows.append(_feature_episode(tmp_path, "lift/train/0999", np.full(10, 5.0), rng))   # not in any split
    calib = sorted(set(ids) - set(test_ids))
    cal = calibrate_sp_vla(tmp_path, rows, calib, ["lift", "stack"])
    used = [e for t in sorted(cal["episodes"]) for e in cal["episodes"][t]]
    assert len(used) == CALIBRATION_TRAJECTORIES == 160 and set(used) <= set(calib)
    assert len(cal["episodes"]["lift"]) == len(cal["episodes"]["stack"]) == 80   # round robin over tasks
    assert cal["v_max"] < 1.0                                                  # 5.0-speed episode never read
    for name, scale, cap in (("x8", 8.0, 4), ("x32", 32.0, 8)):
        v = cal["variants"][name]
        assert (v["motion_scale"], v["max_consecutive"]) == (scale, cap)
        assert v["band"] == [pytest.approx(cal["v_min"] / scale), pytest.approx(cal["v_max"] * scale)]
    with pytest.raises(ValueError, match=r"SP-VLA calibration: no training/validation episodes for task\(s\) \['can'\]"):
        calibrate_sp_vla(tmp_path, rows, calib, ["lift", "can"])


def test_x8_and_x32_conditions_use_the_calibrated_band():
    from ulap.baselines.conditions import baseline_conditions
    from ulap.control.controllers import EpisodeSetup, controller_factory

    cal = {"v_min": 0.123, "v_max": 0.456}
    for cond in baseline_conditions(["sp_vla_official", "sp_vla_x8", "sp_vla_x32"], 7):
        setup = EpisodeSetup(cond, LineVLA(), "t", 0, resource=lambda name: cal if name == "sp_vla_calibration" else None)
        cfg = controller_factory("sp_vla").build(setup).inner.config
        if cond.name == "sp_vla_official":
            assert (cfg.v_min, cfg.v_max) == (PRESETS["official"].v_min, PRESETS["official"].v_max)
        else:
            assert (cfg.v_min, cfg.v_max) == (0.123, 0.456) and cfg.name == cond.name.removeprefix("sp_vla_")
        missing = EpisodeSetup(cond, LineVLA(), "t", 0)
        if cond.name != "sp_vla_official":
            with pytest.raises(ValueError, match=f"condition {cond.name}: the evaluate item has no SP-VLA calibration"):
                controller_factory("sp_vla").build(missing)
