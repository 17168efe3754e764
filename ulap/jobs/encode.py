"""Frozen-encoder features per recorded frame for the `encode` stage, computed once and shared by
every ensemble member (paper App. B "Optional ensemble"). One episode per item; float16 on disk."""
from __future__ import annotations


import numpy as np

from ulap.io.episodes import read_episode
from ulap.io.observation import VIEWS
from ulap.jobs.cache import cached
from ulap.predictor.device import torch_threads
from ulap.predictor.encoders import make_encoder
from ulap.predictor.local_path import OnnxEncoder

BATCH = 8                      # fixed batch: features never depend on which worker ran the episode


def encoder_for(name: str, grid: int, backend: str, theia_path: str = ""):
    """The frame encoder of the encode stage (one thread, fixed batch), once per process."""
    def build():
        kwargs = {"grid": grid, **({"source": theia_path} if name == "theia-tiny" and theia_path else {})}
        enc = make_encoder(name, **kwargs)
        if backend == "onnx":
            return OnnxEncoder(enc, None, threads=1, batch=BATCH)
        enc.batch = BATCH
        return enc
    def build_at_one_thread():   # the ONNX export folds constants with torch: fix the thread count
        with torch_threads(1):
            return build()
    return cached("frame_encoder", (name, grid, backend, theia_path), build_at_one_thread)


def encode_episode(item: dict) -> dict:
    """One episode's features at one torch thread (the encoder's numbers do not depend on the worker), the
    process's thread count restored after."""
    with torch_threads(1):
        return _encode_episode(item)


def _encode_episode(item: dict) -> dict:
    """{frame_steps, features [F, V, C, g, g] float16, state [F, Dp], actions [T, Da]} of one MCAP file."""
    ep = read_episode(item["path"])
    enc = encoder_for(item["encoder"], item["grid"], item["backend"], item.get("theia_path", ""))
    views = [enc.encode(ep[v]) for v in VIEWS]
    feats = np.stack(views, axis=1).astype(np.float16)
    steps = ep["frame_steps"]
    pos = {int(s): i for i, s in enumerate(ep["state_steps"])}
    missing = [int(s) for s in steps if int(s) not in pos]
    if missing:
        raise ValueError(f"{item['path']}: no proprio state recorded at frame steps {missing[:5]}")
    state = ep["states"][[pos[int(s)] for s in steps]]
    return {"frame_steps": steps.astype(np.int64), "features": feats, "state": state.astype(np.float32),
            "actions": ep["actions"].astype(np.float32)}
