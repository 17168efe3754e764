"""Shared pieces of the learned-base tests (conftest.py and the test modules import them): fake
demonstrations, tiny trained checkpoints, a fake frozen encoder and the robosuite action layout."""
import numpy as np

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, TASK, WRIST_IMAGE
from ulap.learned.config import BaseTrainSettings
from ulap.learned.train import save_base, train_base
from ulap.sim.benchmark import ActionLayout
from ulap.training.dataset import build_examples

TASKS = ["lift", "stack"]               # robosuite task ids (the serve test builds a real env for the layout)
CHUNK = 48                              # the base's generated chunk (MIN_CHUNK)
VIEWS, CHANNELS, GRID = 2, 192, 1       # efficientnet-lite0's width; grid 1 keeps the tiny nets small
ACTION_DIM, STATE_DIM = 7, 8
ENCODER = {"encoder": "efficientnet-lite0", "grid": GRID, "backend": "torch", "theia_path": ""}
LAYOUT = ActionLayout(dim=7, position=(0, 1, 2), rotation=(3, 4, 5), gripper=(6,), low=(-1.0,) * 7,
                      high=(1.0,) * 7, gripper_close=1.0, position_scale_m=0.05)
SETTINGS = BaseTrainSettings(epochs=3, batch_size=16, lr=1e-3, seed=0, threads=1)


def fake_episodes(per_task=4, steps=60, seed=0, grid=GRID, channels=CHANNELS):
    """Successful episodes as the encode stage writes them (features float16 [F, 2, C, g, g])."""
    rng = np.random.default_rng(seed)
    out = []
    for t, _ in enumerate(TASKS):
        for i in range(per_task):
            frames = np.arange(0, steps, 2)
            actions = np.clip(rng.normal(0.0, 0.4, (steps, ACTION_DIM)), -1, 1).astype(np.float32)
            actions[:, 6] = np.where(np.arange(steps) > steps // 2, 1.0, -1.0)
            out.append({"task_index": t, "frame_steps": frames,
                        "features": rng.normal(size=(len(frames), VIEWS, channels, grid, grid)).astype(np.float16),
                        "state": rng.normal(size=(len(frames), STATE_DIM)).astype(np.float32),
                        "actions": actions, "episode_id": f"{TASKS[t]}-{i}", "success": True})
    return out


def fake_examples(horizon=CHUNK, **kw):
    return build_examples(fake_episodes(**kw), horizon, pad_history=True)


class FakeEncoder:
    """encode(views uint8 [N, h, w, 3]) -> float32 [N, C, g, g]: a fixed projection of each view's mean colour."""

    def __init__(self, channels=CHANNELS, grid=GRID, seed=5):
        self.proj = np.random.default_rng(seed).normal(size=(3, channels * grid * grid)).astype(np.float32)
        self.shape = (channels, grid, grid)
        self.calls = 0

    def encode(self, views):
        views = np.asarray(views)
        assert views.dtype == np.uint8 and views.ndim == 4 and views.shape[-1] == 3
        self.calls += 1
        mean = views.astype(np.float32).mean(axis=(1, 2)) / 255.0 - 0.5
        return (mean @ self.proj * 4.0).reshape(len(views), *self.shape)


def make_obs(i=0, task="lift", size=32):
    rng = np.random.default_rng(100 + i)
    return {IMAGE: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            WRIST_IMAGE: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            STATE: rng.normal(size=STATE_DIM).astype(np.float32), TASK: task, PROMPT: "lift the cube",
            PRIVILEGED: {"cube_pos": rng.normal(size=3)}}


def trained_dir(root, architecture, examples=None, settings=SETTINGS):
    trained = train_base(examples if examples is not None else fake_examples(), architecture, "tiny", settings,
                         TASKS)
    return save_base(root, trained, encoder=ENCODER, benchmark="robosuite"), trained
