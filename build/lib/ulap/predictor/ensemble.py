"""Ensemble inference (paper §3 "Lightweight ensemble", App. B "Optional ensemble").

Shared frozen features are computed once; each member standardizes its inputs and denormalizes its
chunk with its own training statistics and clips it to the action bounds; chunks are averaged with
equal weights in float32 over all steps and dimensions, including the gripper; absolute rotations are
averaged on SO(3) (App. B CALVIN: the mean rotation matrix projected back onto SO(3)); finally the
gripper is binarized as the evaluator does: to the upper gripper bound at or above the middle of
the bounds, else to the lower one; the bounds are the action layout's (robosuite/MetaWorld [-1, 1]:
>= 0 -> +1, < 0 -> -1; SO-101's absolute [0, 1] command: >= 0.5 -> 1, else 0), -1 / +1 without one.

Which dims are which comes from the benchmark's action layout (`layout=`, an
ulap.sim.benchmark.ActionLayout: bounds, gripper dims, rotation dims). Every backend's rotation dims
are small per-step axis-angle deltas, averaged component-wise like the position dims (as robosuite
always was); the SO(3) average applies to a layout's rotation dims only with `absolute_rotation=True`
(absolute Euler targets, App. B CALVIN), and a layout without rotation dims has none to average.
Without a layout: bounds [-1, 1], the last dim is the gripper (robosuite's 7-D convention).

Two ways to run the K members on the shared features, equal within float rounding (tested):
`member_chunks` / `MembersGraph` one member after another (the reference; offline callers such as the
replay data and the risk embeddings keep its exact bits), and `batched_chunks` / `stacked`, all K in
one batched pass (ulap/predictor/stacked.py), which the local path runs. `local_members` picks the
module the local path runs and falls back to MembersGraph, saying why, where stacking is impossible.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ulap.predictor.model import ULAP, ULAPConfig
from ulap.predictor.stacked import StackedMembers, unstackable_reason

MEMBER_PATHS = ("batched", "per-member")


class EnsembleError(ValueError):
    """Bad ensemble members or inputs (one line)."""


class MemberGraph(nn.Module):
    """One member with its statistics folded in: raw proprio/history in, raw (denormalized) actions out."""

    def __init__(self, member):  # a ulap.training.checkpoint.TrainedMember (config, stats, build_model)
        super().__init__()
        self.model: ULAP = member.build_model()
        s = member.stats.arrays()
        for name, value in s.items():
            self.register_buffer(name, torch.from_numpy(value), persistent=False)

    def forward(self, features, proprio, history, task, language=None):
        p = (proprio - self.proprio_mean) / self.proprio_std
        h = (history - self.history_mean) / self.history_std
        actions, embedding = self.model(features, p, h, task, language)
        return actions * self.action_std + self.action_mean, embedding


class MembersGraph(nn.Module):
    """The K members one after another: shared features in, stacked raw chunks [K, B, H, Da] and
    embeddings [K, B, fusion_dim] out (the reference StackedMembers is tested against)."""

    def __init__(self, graphs: list[MemberGraph]):
        super().__init__()
        self.graphs = nn.ModuleList(graphs)

    def forward(self, features, proprio, history, task, language=None):
        outs = [g(features, proprio, history, task, language) for g in self.graphs]
        return torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs])


def binarize_gripper(actions: np.ndarray, dims=(-1,), low=-1.0, high=1.0) -> np.ndarray:
    """Evaluator's gripper rule: each gripper dim to its upper bound at or above the middle of its
    bounds, else to its lower bound (robosuite [-1, 1]: sign -> +-1, 0 counts as +1, i.e. close).
    `low` / `high`: scalars or per-dim bounds [Da]."""
    out = np.array(actions, dtype=np.float32, copy=True)
    da = out.shape[-1]
    lo = np.broadcast_to(np.asarray(low, dtype=np.float64), (da,))
    hi = np.broadcast_to(np.asarray(high, dtype=np.float64), (da,))
    for d in dims:
        mid = (float(lo[d]) + float(hi[d])) / 2
        out[..., d] = np.where(out[..., d] >= mid, float(hi[d]), float(lo[d]))
    return out


def project_to_so3(m: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to each 3x3 matrix: U diag(1, 1, det(U V^T)) V^T."""
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[..., :, -1] *= d[..., None]
    return u @ vt


def average_rotations(rotations: np.ndarray) -> np.ndarray:
    """Equal-weight mean of K rotation matrices [K, ..., 3, 3], projected back onto SO(3)."""
    r = np.asarray(rotations, dtype=np.float64)
    if r.ndim < 3 or r.shape[-2:] != (3, 3):
        raise EnsembleError(f"average_rotations: shape {r.shape}, expected [K, ..., 3, 3]")
    return project_to_so3(r.mean(axis=0))


def average_euler(angles: np.ndarray, seq: str = "xyz") -> np.ndarray:
    """Average K Euler-angle sets [K, ..., 3] on SO(3) (not component-wise), returning [..., 3]."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(angles, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] != 3:
        raise EnsembleError(f"average_euler: shape {a.shape}, expected [K, ..., 3]")
    mats = Rotation.from_euler(seq, a.reshape(-1, 3)).as_matrix().reshape(a.shape[:-1] + (3, 3))
    mean = average_rotations(mats)
    return Rotation.from_matrix(mean.reshape(-1, 3, 3)).as_euler(seq).reshape(a.shape[1:])


def combine_chunks(chunks: np.ndarray, low, high, gripper_dims=(-1,), binarize: bool = True,
                   rotation_dims=None, rotation_seq: str = "xyz", gripper_bounds=(-1.0, 1.0)) -> np.ndarray:
    """[K, ..., H, Da] denormalized member chunks -> clipped, equal-weight float32 mean (App. B).
    gripper_bounds: (low, high) the gripper dims binarize to (scalars or per-dim [Da]; the layout's
    bounds, robosuite's -1 / +1 by default)."""
    c = np.clip(np.asarray(chunks, dtype=np.float32), low, high)
    out = c.mean(axis=0, dtype=np.float32)
    if rotation_dims is not None:
        rd = list(rotation_dims)
        out[..., rd] = average_euler(c[..., rd], rotation_seq).astype(np.float32)
        out = np.clip(out, low, high)
    return binarize_gripper(out, gripper_dims, *gripper_bounds) if binarize else out


class Ensemble:
    """K predictors sharing one feature computation; `predict` -> (actions [B, H, Da], embeddings
    [K, B, fusion_dim])."""

    def __init__(self, members, action_low=None, action_high=None, gripper_dims=(-1,), binarize: bool = True,
                 rotation_dims=None, rotation_seq: str = "xyz", layout=None, absolute_rotation: bool = False):
        """`layout` (an ActionLayout) sets the bounds, the gripper dims and, with absolute_rotation,
        the rotation dims averaged on SO(3) (module docstring); it overrides those arguments."""
        members = [members] if hasattr(members, "state_dict") else list(members)
        if not members:
            raise EnsembleError("ensemble: no members")
        config = members[0].config
        for k, m in enumerate(members[1:], 1):
            if m.config != config:
                raise EnsembleError(f"ensemble: member {k} config differs from member 0's")
        self.config: ULAPConfig = config
        if layout is not None:
            if int(layout.dim) != config.action_dim:
                raise EnsembleError(f"ensemble: the action layout has {layout.dim} dims, the members "
                                    f"predict {config.action_dim}")
            action_low, action_high, gripper_dims = layout.low, layout.high, tuple(layout.gripper)
            rotation_dims = tuple(layout.rotation) if absolute_rotation and layout.rotation else None
            self.gripper_bounds = (np.asarray(layout.low, np.float32), np.asarray(layout.high, np.float32))
        else:   # robosuite's convention: the gripper binarizes to -1 / +1 whatever the clip bounds
            self.gripper_bounds = (-1.0, 1.0)
        self.members = members
        self.graphs = [MemberGraph(m).eval() for m in members]
        da = config.action_dim
        self.low = np.broadcast_to(np.asarray(-1.0 if action_low is None else action_low, np.float32), (da,)).copy()
        self.high = np.broadcast_to(np.asarray(1.0 if action_high is None else action_high, np.float32), (da,)).copy()
        if np.any(self.low > self.high):
            raise EnsembleError("ensemble: action_low exceeds action_high")
        self.gripper_dims, self.binarize = tuple(gripper_dims), binarize
        self.rotation_dims, self.rotation_seq = rotation_dims, rotation_seq
        self.unstackable = unstackable_reason(config)   # None: the members can run as StackedMembers
        self._stacked = None

    def __len__(self) -> int:
        return len(self.members)

    @property
    def stacked(self) -> StackedMembers:
        """All members as one batched module (built on first use; eval mode). StackingError where
        `self.unstackable` says why not."""
        if self._stacked is None:
            self._stacked = StackedMembers(self.graphs).eval()
        return self._stacked

    def local_members(self, path: str = "batched") -> tuple[nn.Module, str]:
        """(module, path used) for the local path: `stacked` for "batched" unless the config cannot be
        stacked (then MembersGraph, path "per-member"); MembersGraph for "per-member"."""
        if path not in MEMBER_PATHS:
            raise EnsembleError(f"members path {path!r}: expected one of {MEMBER_PATHS}")
        if path == "batched" and self.unstackable is None:
            return self.stacked, "batched"
        return MembersGraph(self.graphs).eval(), "per-member"

    def check_inputs(self, features, proprio, history, task, language=None):
        c = self.config
        f = np.asarray(features, dtype=np.float32)
        b = f.shape[0] if f.ndim == 5 and f.shape[0] > 0 else -1
        checks = [("features", f, (b, c.num_views, c.feature_dim, c.grid, c.grid)),
                  ("proprio", np.asarray(proprio, np.float32), (b, c.proprio_dim)),
                  ("history", np.asarray(history, np.float32), (b, c.horizon, c.action_dim))]
        if c.language_dim is not None:
            checks.append(("language", np.asarray(language, np.float32), (b, c.language_dim)))
        out = []
        for name, arr, want in checks:
            if arr.shape != want:
                raise EnsembleError(f"{name}: shape {arr.shape}, expected {list(want)}")
            if not np.all(np.isfinite(arr)):
                raise EnsembleError(f"{name}: contains NaN or inf")
            out.append(torch.from_numpy(np.ascontiguousarray(arr)))
        t = np.asarray(task)
        if t.shape != (b,) or not np.issubdtype(t.dtype, np.integer) or t.min() < 0 or t.max() >= c.num_tasks:
            raise EnsembleError(f"task: got {t.dtype} {t.shape}, expected [{b}] ints in [0, {c.num_tasks})")
        out.insert(3, torch.from_numpy(t.astype(np.int64)))
        return out if c.language_dim is not None else out + [None]

    def member_chunks(self, features, proprio, history, task, language=None):
        """Denormalized (unclipped) chunks [K, B, H, Da] and embeddings [K, B, fusion_dim], float32
        numpy, member by member."""
        args = self.check_inputs(features, proprio, history, task, language)
        chunks, embs = [], []
        with torch.inference_mode():
            for g in self.graphs:
                a, e = g(*args)
                chunks.append(a.numpy())
                embs.append(e.numpy())
        return np.stack(chunks), np.stack(embs)

    def batched_chunks(self, features, proprio, history, task, language=None):
        """`member_chunks` computed by `stacked` (all K members in one batched pass), equal within float
        rounding; member by member where the config cannot be stacked (`self.unstackable`)."""
        if self.unstackable is not None:
            return self.member_chunks(features, proprio, history, task, language)
        args = self.check_inputs(features, proprio, history, task, language)
        with torch.inference_mode():
            chunks, embs = self.stacked(*args)
        return chunks.numpy(), embs.numpy()

    def combine(self, chunks: np.ndarray) -> np.ndarray:
        return combine_chunks(chunks, self.low, self.high, self.gripper_dims, self.binarize,
                              self.rotation_dims, self.rotation_seq, self.gripper_bounds)

    def predict(self, features, proprio, history, task, language=None):
        chunks, embs = self.member_chunks(features, proprio, history, task, language)
        return self.combine(chunks), embs
