"""The learned base behind `ulap serve --policy learned --checkpoint DIR` (ulap/cli/serve.py), and so
behind `ulap proxy --upstream ws://...` as the VLA a proxy fronts.

The server asks its factory for one policy per connection (ulap/remote/server.py), so everything heavy
is loaded once per process and (checkpoint directory, threads):
* the checkpoint (train.py load_base);
* the frozen encoder its features came from, from base.json's `encoder` fields, built as the encode
  stage builds it (ulap/jobs/encode.py encoder_for): `make_encoder(name, grid=...)` (theia-tiny from
  `theia_path` when set), and for backend "onnx" the same network exported and run by ONNX Runtime
  (ulap.predictor.local_path.OnnxEncoder), so the served features are the ones the base was trained on;
* the action layout (bounds, gripper dims) of the checkpoint's benchmark: ulap/sim/benchmark.py has no
  accessor for a task's ActionLayout without an env, so an env of the checkpoint's first task is built
  once at 64 px, its `action` kept and the env closed (the layout is the benchmark's, the same for all
  its tasks).
Each connection gets a shallow copy of one loaded LearnedBasePolicy: network, encoder and layout are
shared (inference runs in eval mode without gradients), the episode's task is its own.
"""
from __future__ import annotations

import copy
import threading
from pathlib import Path

from ulap.learned.config import BaseError
from ulap.learned.policy import LearnedBasePolicy
from ulap.learned.train import BaseCheckpoint, load_base
from ulap.predictor.encoders import make_encoder
from ulap.predictor.local_path import OnnxEncoder
from ulap.sim.benchmark import ActionLayout
from ulap.sim.registry import get_benchmark

ENCODER_BATCH = 8          # the encode stage's fixed batch (ulap/jobs/encode.py)
LAYOUT_CAMERA = 64         # smallest camera side an env accepts; only its action layout is read

_LOCK = threading.Lock()
_PROTOTYPES: dict[tuple, LearnedBasePolicy] = {}
_LAYOUTS: dict[str, ActionLayout] = {}


def frozen_encoder(ckpt: BaseCheckpoint):
    """The encoder named by the checkpoint's base.json (`encoder`, `grid`, `backend`, `theia_path`)."""
    kwargs = {"grid": ckpt.grid, **({"source": ckpt.theia_path} if ckpt.encoder == "theia-tiny" and
                                    ckpt.theia_path else {})}
    enc = make_encoder(ckpt.encoder, **kwargs)
    if ckpt.backend == "onnx":
        return OnnxEncoder(enc, None, threads=1, batch=ENCODER_BATCH)
    if ckpt.backend != "torch":
        raise BaseError(f"{ckpt.directory}: encoder.backend: expected 'torch' or 'onnx', got {ckpt.backend!r}")
    enc.batch = ENCODER_BATCH
    return enc


def action_layout(ckpt: BaseCheckpoint) -> ActionLayout:
    """The action layout of the checkpoint's benchmark (module docstring), once per benchmark."""
    if not ckpt.benchmark:
        raise BaseError(f"{ckpt.directory}: benchmark: missing from base.json (needed for the action bounds)")
    if not ckpt.tasks:
        raise BaseError(f"{ckpt.directory}: tasks: empty")
    if ckpt.benchmark not in _LAYOUTS:
        env = get_benchmark(ckpt.benchmark).make_env(ckpt.tasks[0], LAYOUT_CAMERA)
        try:
            _LAYOUTS[ckpt.benchmark] = env.action
        finally:
            env.close()
    return _LAYOUTS[ckpt.benchmark]


def learned_base_policy(checkpoint: str = "", chunk_length: int | None = None, threads: int = 1,
                        name: str = "learned_base") -> LearnedBasePolicy:
    """A LearnedBasePolicy of the checkpoint in `checkpoint` returning `chunk_length` actions per call
    (default: all the base generates); one per call, sharing one loaded model (module docstring)."""
    if not checkpoint:
        raise BaseError("learned base: no checkpoint directory given (ulap serve --policy learned --checkpoint DIR)")
    key = (str(Path(checkpoint).resolve()), None if chunk_length is None else int(chunk_length), int(threads), name)
    with _LOCK:
        proto = _PROTOTYPES.get(key)
        if proto is None:
            ckpt = load_base(checkpoint)
            length = ckpt.chunk if chunk_length is None else chunk_length
            proto = LearnedBasePolicy(ckpt, frozen_encoder(ckpt), length, action_layout(ckpt), threads=threads,
                                      name=name)
            _PROTOTYPES[key] = proto
    policy = copy.copy(proto)
    policy.task = None
    return policy
