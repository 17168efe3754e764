"""The train artifact the proxy's tests load (`train_dir`)."""
import json

import numpy as np
import pytest
import torch

H = 16


@pytest.fixture(scope="module")
def train_dir(tmp_path_factory):
    """A train artifact like the `train` stage's: train.json, members/K, risk bank (App. D)."""
    from safetensors.numpy import save_file

    from ulap.control.risk import EmbeddingRisk
    from ulap.predictor.model import ULAP, ULAPConfig
    from ulap.training.checkpoint import TrainedMember, save_member
    from ulap.training.dataset import NormStats

    root = tmp_path_factory.mktemp("train")
    cfg = ULAPConfig(horizon=H, action_dim=7, proprio_dim=8, num_views=2, grid=7, num_tasks=1)
    for k in range(2):
        torch.manual_seed(100 + k)
        rng = np.random.default_rng(k)
        stats = NormStats(tuple(rng.uniform(-0.1, 0.1, 7)), tuple(rng.uniform(0.2, 0.6, 7)), (0.0,) * 8,
                          (0.5,) * 8, (0.0,) * 7, (0.4,) * 7)
        save_member(root / "members" / str(k), TrainedMember(cfg, stats, ULAP(cfg).state_dict(), selected_epoch=1))
    rng = np.random.default_rng(7)
    arrays, meta = EmbeddingRisk().fit({"lift": rng.normal(size=(40, 256))}, {"lift": rng.normal(size=(20, 256))},
                                       k=4).to_arrays()
    save_file(arrays, str(root / "risk.safetensors"))
    (root / "risk.json").write_text(json.dumps(meta))
    (root / "train.json").write_text(json.dumps({"tasks": ["lift"], "members": 2, "encoder": "efficientnet-lite0",
                                                 "grid": 7, "horizon": H}))
    return str(root)
