"""Recorded teacher episodes -> replay trajectories (paper App. D "Offline comparison").

At each decision boundary t = d*H of a recorded episode: the teacher's chunk (what the VLA returned,
and executed), ULAP's prediction from the recorded views/proprio/executed history, and the three
candidate signals (image change, action change, embedding-risk distance) for decisions 1..D-1.
"""
from __future__ import annotations

import numpy as np

from ulap.analysis.offline.replay import ReplayTrajectory
from ulap.analysis.offline.signals import action_change_series, image_change_series
from ulap.predictor.device import torch_threads
from ulap.predictor.ensemble import Ensemble


def trajectory(features: dict, actions: np.ndarray, task: str, task_index: int, horizon: int,
               member, risk, where: str, layout=None) -> ReplayTrajectory | None:
    """None when the episode has fewer than two decisions (nothing to schedule). `layout`: the
    benchmark's ActionLayout (bounds and gripper dims of ULAP's prediction, as in closed loop);
    None: robosuite's [-1, 1] with the last dim the gripper."""

    T = len(actions)
    bounds = np.arange(0, T, horizon)
    if len(bounds) < 2:
        return None
    pos = {int(s): i for i, s in enumerate(features["frame_steps"])}
    missing = [int(b) for b in bounds if int(b) not in pos]
    if missing:
        raise ValueError(f"{where}: no recorded frame at decision boundaries {missing[:4]}")
    idx = [pos[int(b)] for b in bounds]
    teacher = np.zeros((len(bounds), horizon, actions.shape[1]), np.float32)
    steps = np.zeros(len(bounds), np.int64)
    history = np.zeros((len(bounds), horizon, actions.shape[1]), np.float32)
    for d, b in enumerate(bounds):
        seg = actions[b:b + horizon]
        teacher[d, :len(seg)] = seg
        teacher[d, len(seg):] = seg[-1]
        steps[d] = len(seg)
        past = actions[max(0, b - horizon):b]
        history[d, horizon - len(past):] = past
    feats = features["features"][idx].astype(np.float32)
    ens = Ensemble([member], binarize=True, **({"layout": layout} if layout is not None else {}))
    # one intra-op thread: at two, torch's CPU kernels give results that depend on the input buffers'
    # alignment (measured ~4e-7 apart), i.e. on the process's heap history, not only on the inputs
    with torch_threads(1):
        pred, emb = ens.predict(feats, features["state"][idx], history, np.full(len(bounds), task_index))
    std = np.asarray(member.stats.action_std, np.float64)
    signals = {"image_change": image_change_series(feats),
               "action_change": action_change_series(teacher, pred, std, steps),
               "embedding_risk": np.asarray(risk.distance(task, emb[0][1:]), np.float64).reshape(-1)}
    return ReplayTrajectory(task=task, teacher=teacher, predicted=pred, signals=signals, steps=steps)
