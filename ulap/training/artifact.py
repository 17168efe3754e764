"""The `train` artifact as its readers see it: `train.json` as a typed record (read in one place), and
the local predictor and embedding-risk bank loaded from the artifact's folder.

Layout: train.json, members/K (ulap.training.checkpoint), risk.json + risk.safetensors (App. D; only
when the split had validation episodes).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from safetensors.numpy import load_file

from ulap.control.risk import EmbeddingRisk
from ulap.predictor.device import torch_threads
from ulap.predictor.encoders import make_encoder
from ulap.predictor.local_path import LocalPredictor
from ulap.training.checkpoint import TrainingError, load_member

INFO = "train.json"
RISK_META, RISK_ARRAYS = "risk.json", "risk.safetensors"


@dataclass(frozen=True)
class TrainInfo:
    """train.json: the tasks (predictor task index = position) and their instructions (what a client's
    prompt names; empty in artifacts written before they were recorded), members, the frozen encoder the
    features came from, the predictor's history horizon, and the split and selection of each member."""
    tasks: list
    members: int
    encoder: str
    grid: int
    horizon: int
    encoder_kwargs: dict = field(default_factory=dict)
    examples: int = 0
    risk_k: int | None = None
    partitions: list = field(default_factory=list)
    selected_epochs: list = field(default_factory=list)
    instructions: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def write(self, directory) -> None:
        (Path(directory) / INFO).write_text(json.dumps(self.to_dict(), indent=1, sort_keys=True) + "\n")

    @classmethod
    def read(cls, directory) -> "TrainInfo":
        path = Path(directory) / INFO
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise TrainingError(f"{path}: not a readable train.json ({exc})") from None
        if not isinstance(data, dict):
            raise TrainingError(f"{path}: expected a JSON object, got {type(data).__name__}")
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        missing = sorted(k for k in ("tasks", "members", "encoder", "grid") if k not in data)
        if unknown or missing:
            raise TrainingError(f"{path}: " + "; ".join(
                ([f"unknown fields {unknown}"] if unknown else []) + ([f"missing fields {missing}"] if missing else [])))
        if not isinstance(data["members"], int) or isinstance(data["members"], bool) or data["members"] < 1:
            raise TrainingError(f"{path}: field 'members': expected an integer >= 1, got {data['members']!r}")
        if not isinstance(data["tasks"], list) or not data["tasks"]:
            raise TrainingError(f"{path}: field 'tasks': expected a non-empty list, got {data['tasks']!r}")
        data.setdefault("horizon", 16)   # artifacts written before the horizon was recorded: H = 16
        return cls(**data)

    def task_index(self, task: str) -> int:
        return self.tasks.index(task)


def load_local_predictor(train_dir, members: int, backend: str, threads: int, layout=None) -> LocalPredictor:
    """The first `members` trained members with their frozen encoder as a LocalPredictor. `layout` (the
    env's ActionLayout) gives the bounds and gripper dims chunks are combined with (App. B); None:
    robosuite's [-1, 1] with the last dim the gripper. ONNX backends export into a temporary folder,
    removed once loaded, at `threads` torch threads (the export folds constants with torch, whose results depend on it)."""
    info = TrainInfo.read(train_dir)
    if not 1 <= members <= info.members:
        raise TrainingError(f"{Path(train_dir) / INFO}: {members} member(s) requested, the artifact has {info.members}")
    with torch_threads(threads):
        loaded = [load_member(Path(train_dir) / f"members/{k}") for k in range(members)]
        encoder = make_encoder(info.encoder, grid=info.grid, **info.encoder_kwargs)
        return LocalPredictor(encoder, loaded, backend=backend, threads=threads,
                              **({"layout": layout} if layout is not None else {}))


def load_risk(train_dir) -> EmbeddingRisk:
    """The embedding-risk bank of the risk-aware scheduler (App. D)."""
    path = Path(train_dir) / RISK_META
    if not path.is_file():
        raise ValueError(f"{path}: missing: the risk-aware scheduler (App. D) needs train's embedding-risk "
                         f"bank, which train writes only with validation episodes (set evaluate.risk_aware "
                         f"= false, or collect more successful rollouts)")
    meta = json.loads(path.read_text())
    return EmbeddingRisk.from_arrays(load_file(str(Path(train_dir) / RISK_ARRAYS)), meta)
