"""Library jobs leave no process-global torch state behind: a job run in the main process (--workers 1)
must not change what a later stage computes there (the thread count changes CPU results)."""
import numpy as np
import torch

from ulap.io.episodes import episode_bytes
from ulap.jobs.cache import clear
from ulap.jobs.encode import encode_episode
from ulap.predictor.device import torch_threads


def test_torch_threads_sets_and_restores():
    before = torch.get_num_threads()
    other = 1 if before != 1 else 2
    with torch_threads(other):
        assert torch.get_num_threads() == other
    assert torch.get_num_threads() == before
    try:
        with torch_threads(other):
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    assert torch.get_num_threads() == before


def _episode(tmp_path, frames=2, size=64):
    rng = np.random.default_rng(0)
    img = [rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for _ in range(frames)]
    ep = {"success": True, "steps": frames, "decisions": 1, "schedule": "V", "vla_calls": 1, "local_calls": 0,
          "actions": np.zeros((frames, 7), np.float32), "sources": "V" * frames,
          "initial_state": np.zeros(3), "boundaries": np.zeros(1, np.int64),
          "chunks": [{"decision": 0, "step": 0, "source": "V", "chunk": np.zeros((16, 7), np.float32)}],
          "frames": [{"step": i, "state": np.zeros(8, np.float32), "agentview_image": img[i],
                      "eye_in_hand_image": img[i]} for i in range(frames)],
          "states": np.zeros((frames + 1, 8), np.float32), "metadata": {"task": "lift"}}
    path = tmp_path / "ep.mcap"
    path.write_bytes(episode_bytes(ep, image_format="png"))
    return path


def test_encode_job_runs_at_one_thread_and_restores_the_process_count(tmp_path):
    path = _episode(tmp_path)
    item = {"path": str(path), "encoder": "efficientnet-lite0", "grid": 7, "backend": "torch"}
    clear("frame_encoder")                       # the encoder is built inside the first job
    torch.set_num_threads(2)
    a = encode_episode(item)
    assert torch.get_num_threads() == 2          # before the fix the encoder's build left it at 1
    torch.set_num_threads(1)
    b = encode_episode(item)
    assert torch.get_num_threads() == 1
    torch.set_num_threads(2)
    assert np.array_equal(a["features"], b["features"])   # the job fixes its own thread count
