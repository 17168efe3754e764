"""Ensemble rules (App. B "Optional ensemble"): own-stat denormalization, clipping before an equal-weight
float32 mean over all dims incl. the gripper, gripper binarization, SO(3) rotation averaging."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from ulap.predictor.ensemble import (
    Ensemble,
    EnsembleError,
    average_euler,
    average_rotations,
    binarize_gripper,
    combine_chunks,
    project_to_so3,
)
from ulap.predictor.model import ULAP, ULAPConfig
from ulap.training.checkpoint import TrainedMember
from ulap.training.dataset import NormStats

torch.set_num_threads(1)
CFG = ULAPConfig(horizon=3, action_dim=7, proprio_dim=8, num_views=2, grid=1, num_tasks=2)


def member(seed=0, action_mean=0.0, action_std=1.0, config=CFG):
    torch.manual_seed(seed)
    state = {k: v.clone() for k, v in ULAP(config).state_dict().items()}
    stats = NormStats((action_mean,) * 7, (action_std,) * 7, (0.0,) * 8, (1.0,) * 8, (0.0,) * 7, (1.0,) * 7)
    return TrainedMember(config, stats, state)


def inputs(b=2, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((b, 2, 192, 1, 1)).astype(np.float32), rng.standard_normal((b, 8)),
            rng.uniform(-1, 1, (b, 3, 7)), np.arange(b) % 2)


def test_each_member_denormalizes_with_its_own_stats():
    a, b = member(0, 0.0, 1.0), member(0, 0.3, 0.1)    # same weights, different action stats
    chunks, embs = Ensemble([a, b], binarize=False).member_chunks(*inputs())
    assert np.allclose(chunks[1], chunks[0] * 0.1 + 0.3, atol=1e-5)
    assert chunks.shape == (2, 2, 3, 7) and embs.shape == (2, 2, 256)


def test_clip_before_equal_weight_float32_mean_including_gripper():
    low, high = -np.ones(7), np.ones(7)
    a = np.full((3, 7), 3.0)                            # clipped to 1 before averaging
    b = np.full((3, 7), -0.5)
    out = combine_chunks(np.stack([a, b]), low, high, binarize=False)
    assert out.dtype == np.float32 and np.allclose(out, 0.25)   # not clip(1.25) = 1
    a[:, -1], b[:, -1] = 0.8, -0.2                       # gripper averaged like every other dim: 0.3
    assert np.allclose(combine_chunks(np.stack([a, b]), low, high, binarize=False)[:, -1], 0.3)
    assert np.all(combine_chunks(np.stack([a, b]), low, high)[:, -1] == 1.0)
    a[:, -1], b[:, -1] = 0.2, -0.6                       # mean -0.2 -> open
    assert np.all(combine_chunks(np.stack([a, b]), low, high)[:, -1] == -1.0)


def test_binarize_gripper_sign_rule():
    x = np.array([[0.0, 0.3, -0.01], [-2.0, 0.0, 1e-6]], np.float32)
    assert np.array_equal(binarize_gripper(x), np.array([[0.0, 0.3, -1.0], [-2.0, 0.0, 1.0]], np.float32))


def test_predict_equals_manual_average_and_bounds():
    low, high = np.full(7, -0.05), np.full(7, 0.05)
    ens = Ensemble([member(1), member(2, 0.02, 0.5)], action_low=low, action_high=high)
    chunks, _ = ens.member_chunks(*inputs())
    actions, embs = ens.predict(*inputs())
    manual = np.clip(chunks, low, high).mean(0)
    assert np.allclose(actions[..., :6], manual[..., :6], atol=1e-7)
    assert set(np.unique(actions[..., 6])) <= {-1.0, 1.0}
    assert np.allclose(np.linalg.norm(embs, axis=-1), 1.0, atol=1e-5)
    single = Ensemble(member(1), action_low=low, action_high=high)
    assert single.predict(*inputs())[0].shape == (2, 3, 7) and len(single) == 1


def test_so3_projection_and_rotation_mean():
    rng = np.random.default_rng(0)
    m = rng.standard_normal((5, 3, 3))
    r = project_to_so3(m)
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(r), 1.0)
    rz = Rotation.from_euler("z", [[0.4], [-0.4]]).as_matrix()
    assert np.allclose(average_rotations(rz), np.eye(3), atol=1e-9)
    same = Rotation.random(1, random_state=1).as_matrix()
    assert np.allclose(average_rotations(np.stack([same, same])), same, atol=1e-9)


def test_euler_average_handles_wraparound():
    yaw = np.deg2rad([[0.0, 0.0, 179.0], [0.0, 0.0, -179.0]])   # naive mean would be 0
    mean = average_euler(yaw)
    assert abs(abs(mean[2]) - np.pi) < 1e-6
    chunks = np.zeros((2, 3, 7), np.float32)
    chunks[:, :, 3:6] = yaw[:, None, :]
    out = combine_chunks(chunks, np.full(7, -4.0), np.full(7, 4.0), binarize=False, rotation_dims=(3, 4, 5))
    assert np.allclose(np.abs(out[:, 5]), np.pi, atol=1e-5)
    assert np.allclose(out[:, :3], 0.0)


def test_bad_members_and_inputs():
    other = ULAPConfig(**{**CFG.to_dict(), "horizon": 4})
    with pytest.raises(EnsembleError, match="member 1 config differs"):
        Ensemble([member(0), member(0, config=other)])
    ens = Ensemble([member(0)])
    f, p, h, t = inputs()
    with pytest.raises(EnsembleError, match="history"):
        ens.predict(f, p, h[:, :2], t)
    with pytest.raises(EnsembleError, match="task"):
        ens.predict(f, p, h, np.array([0, 5]))
    with pytest.raises(EnsembleError, match="features"):
        ens.predict(np.zeros((2, 2, 1280, 1, 1)), p, h, t)
