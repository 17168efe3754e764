"""A trained ULAP member on disk: weights.safetensors + member.json (config, normalization statistics,
selection, partition) + curves.csv. Loading checks every tensor against the config (one-line errors)."""
from __future__ import annotations

import csv
import math
import hashlib
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from ulap.predictor.model import ULAP, ModelConfigError, ULAPConfig
from ulap.training.dataset import DatasetError, NormStats, Partition

MEMBER_FORMAT = "ulap-member/1"
CURVE_COLUMNS = ("epoch", "train_loss", "val_loss", "val_macro_rmse", "lr")
# wall clock, kept apart so the deterministic files never change between runs: seconds = the whole
# epoch incl. validation; samples_per_s = training steps only
TIMING_COLUMNS = ("epoch", "seconds", "samples_per_s")
TIMING_FILE = "timing.csv"


class TrainingError(ValueError):
    """Bad training input or checkpoint (one line)."""


@dataclass
class TrainedMember:
    config: ULAPConfig
    stats: NormStats
    state_dict: dict[str, torch.Tensor]
    curves: list[dict] = field(default_factory=list)
    selected_epoch: int = 0
    partition: Partition | None = None
    train_config: dict = field(default_factory=dict)

    def build_model(self) -> ULAP:
        model = ULAP(self.config)
        model.load_state_dict(self.state_dict, strict=True)
        return model.eval()

    def weights_sha256(self) -> str:
        return weights_sha256(self.state_dict)


def weights_sha256(state_dict: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode() + str(tuple(t.shape)).encode() + t.numpy().tobytes())
    return h.hexdigest()


def save_member(directory, member: TrainedMember) -> Path:
    """weights.safetensors + member.json (config, stats, selection, partition) + curves.csv, and the
    per-epoch wall clock in timing.csv (a volatile output)."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in member.state_dict.items()}
    save_file(state, str(out / "weights.safetensors"))
    meta = {"format": MEMBER_FORMAT, "config": member.config.to_dict(), "stats": member.stats.to_dict(),
            "selected_epoch": member.selected_epoch, "train_config": member.train_config,
            "partition": member.partition.to_dict() if member.partition else None,
            "weights_sha256": weights_sha256(state)}
    (out / "member.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    for name, columns in (("curves.csv", CURVE_COLUMNS), (TIMING_FILE, TIMING_COLUMNS)):
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        for row in member.curves:
            writer.writerow({k: row.get(k, "") for k in columns})
        (out / name).write_text(buf.getvalue())
    return out


def load_member(directory, expected: ULAPConfig | None = None) -> TrainedMember:
    """Load a saved member; wrong shapes, missing stats or a config/feature-width mismatch: one line."""
    d = Path(directory)
    meta_path, weights_path = d / "member.json", d / "weights.safetensors"
    for p in (meta_path, weights_path):
        if not p.is_file():
            raise TrainingError(f"checkpoint {d}: missing {p.name}")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TrainingError(f"{meta_path}: not valid JSON ({exc.msg if hasattr(exc, 'msg') else exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != MEMBER_FORMAT:
        raise TrainingError(f"{meta_path}: format is not {MEMBER_FORMAT!r}")
    try:
        config = ULAPConfig.from_dict(meta.get("config") or {}, where=f"{meta_path}: config")
    except ModelConfigError as exc:
        raise TrainingError(str(exc)) from None
    if expected is not None and expected != config:
        diff = [f"{k} {getattr(config, k)!r} (expected {getattr(expected, k)!r})"
                for k in config.to_dict() if getattr(config, k) != getattr(expected, k)]
        what = "feature width mismatch: " if config.feature_dim != expected.feature_dim else ""
        raise TrainingError(f"checkpoint {d}: {what}config differs: {', '.join(diff)}")
    try:
        stats = NormStats.from_dict(meta.get("stats"), where=f"{meta_path}: stats",
                                    action_dim=config.action_dim, proprio_dim=config.proprio_dim)
    except DatasetError as exc:
        raise TrainingError(str(exc)) from None
    try:
        state = load_file(str(weights_path))
    except Exception as exc:  # safetensors raises its own error types
        raise TrainingError(f"{weights_path}: unreadable safetensors ({type(exc).__name__})") from None
    want = ULAP(config).state_dict()
    missing, extra = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    if missing or extra:
        raise TrainingError(f"{weights_path}: tensors missing {missing[:3]} / unexpected {extra[:3]} for the config")
    for name, t in want.items():
        if tuple(state[name].shape) != tuple(t.shape):
            raise TrainingError(f"{weights_path}: tensor {name} has shape {tuple(state[name].shape)}, "
                                f"the config expects {tuple(t.shape)}")
    curves = []
    if (d / "curves.csv").is_file():
        with open(d / "curves.csv", newline="") as fh:
            curves = [{k: (int(v) if k == "epoch" else float(v)) if v not in ("", None) else float("nan")
                       for k, v in r.items()} for r in csv.DictReader(fh)]
    part = meta.get("partition")
    return TrainedMember(config=config, stats=stats, state_dict=state, curves=curves,
                         selected_epoch=int(meta.get("selected_epoch", 0)),
                         partition=Partition.from_dict(part) if part else None,
                         train_config=meta.get("train_config") or {})


def selected_row(curves: list[dict], metric: str) -> dict:
    """The epoch validation selects (App. B: "validation selects the checkpoint"): the row with the lowest
    finite `metric`, the earliest on ties; the last row when no epoch has a finite one (no validation
    episodes in a tiny run), which is what the trainers keep then."""
    finite = [r for r in curves if math.isfinite(r[metric])]
    return min(finite, key=lambda r: (r[metric], r["epoch"])) if finite else curves[-1]
