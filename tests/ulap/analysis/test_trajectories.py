"""Replay trajectories (App. D) are a function of the recorded episode alone: the same arrays give the same
bytes whatever the process's torch thread count or the alignment of the buffers that hold them."""
import numpy as np
import torch

from ulap.analysis.offline.trajectories import trajectory
from ulap.predictor.device import torch_threads
from ulap.predictor.model import ULAP, preset_config
from ulap.training.checkpoint import TrainedMember
from ulap.training.dataset import NormStats

H, DECISIONS = 16, 8


class Risk:
    def distance(self, task, emb):
        return np.linalg.norm(np.asarray(emb, np.float64), axis=-1)


def member():
    config = preset_config("embedded-default", 3)
    torch.manual_seed(0)
    state = {k: v.clone() for k, v in ULAP(config).state_dict().items()}
    stats = NormStats((0.0,) * 7, (1.0,) * 7, (0.0,) * 8, (1.0,) * 8, (0.0,) * 7, (1.0,) * 7)
    return TrainedMember(config, stats, state)


def shifted(arr, offset):
    """A copy of `arr` whose data starts `offset` bytes past a 64-byte boundary."""
    buf = np.zeros(arr.nbytes + 128, np.uint8)
    start = (-buf.ctypes.data) % 64 + offset
    out = np.frombuffer(buf.data, dtype=arr.dtype, count=arr.size, offset=start).reshape(arr.shape)
    out[...] = arr
    return out


def test_trajectory_bytes_do_not_depend_on_threads_or_buffer_alignment():
    rng = np.random.default_rng(0)
    m = member()
    c = m.config
    features = {"frame_steps": np.arange(DECISIONS) * H,
                "features": rng.standard_normal((DECISIONS, c.num_views, c.feature_dim, c.grid, c.grid)).astype(np.float32),
                "state": rng.standard_normal((DECISIONS, c.proprio_dim)).astype(np.float32)}
    actions = rng.uniform(-1, 1, (DECISIONS * H, c.action_dim)).astype(np.float32)
    runs = []
    for threads, offset in [(1, 0), (2, 0), (2, 4), (2, 8), (2, 16)]:
        arrays = {k: shifted(v, offset) for k, v in features.items()}
        with torch_threads(threads):
            t = trajectory(arrays, shifted(actions, offset), "lift", 0, H, m, Risk(), "test")
        runs.append((t.predicted.tobytes(), {k: v.tobytes() for k, v in t.signals.items()}))
    assert all(r == runs[0] for r in runs[1:])
