"""Training ACT on the ULAP corpus (paper App. B "ACT, SP-VLA, and RT-Cache comparison": "trained on the
same successful VLA-JEPA rollout corpus and episode splits as ULAP", validation-selected), and its
safetensors checkpoint.

Examples are ULAP's (ulap.training.dataset.build_examples: stride-four frames of successful episodes, the
next H executed actions, steps past the episode end masked); ACT reads the current views' frozen features,
the proprio and the task, never the action history. Proprio and actions are standardized with the
training partition's statistics (LeRobot's MEAN_STD). Optimizer: AdamW (LeRobot's preset: lr 1e-5, weight
decay 1e-4, no schedule; gradient norm clipped at 10, LeRobot's training default). Loss: L1 + beta KL,
beta = 10 (`act_loss`). Selection: the epoch with the lowest validation L1 of the deployed predictor (z = 0,
eval mode), on standardized actions over the valid target steps.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ulap.baselines.act.model import ACT, ACTConfig, ACTError, act_loss, parameter_count
from ulap.training.dataset import Examples, NormStats, Partition, compute_stats
from ulap.training.heap import steady_heap

WEIGHTS, META = "model.safetensors", "act.json"
FORMAT = "ulap.act.v1"
CURVE_COLUMNS = ["epoch", "train_loss", "train_l1", "train_kl", "val_l1", "seconds"]


@dataclass(frozen=True)
class ACTTrainConfig:
    epochs: int = 120                 # App. B: "the same 120-epoch budget" as ULAP
    batch_size: int = 8               # LeRobot's default batch size
    lr: float = 1e-5                  # LeRobot ACT preset
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    seed: int = 0
    threads: int = 2
    eval_batch: int = 256
    max_train_examples: int = 0       # 0 = all; a seeded subset otherwise (CPU budget)


@dataclass
class TrainedACT:
    config: ACTConfig
    stats: NormStats
    state_dict: dict
    curves: list = field(default_factory=list)
    selected_epoch: int = 0
    partition: Partition | None = None
    train_config: dict = field(default_factory=dict)
    tasks: list = field(default_factory=list)

    def build_model(self) -> ACT:
        model = ACT(self.config)
        model.load_state_dict(self.state_dict)
        return model.eval()


def _tensors(ex: Examples, rows: np.ndarray, stats: NormStats) -> dict[str, torch.Tensor]:
    s = stats.arrays()
    return {"proprio": torch.from_numpy((ex.proprio[rows] - s["proprio_mean"]) / s["proprio_std"]),
            "target": torch.from_numpy((ex.target[rows] - s["action_mean"]) / s["action_std"]),
            "pad": torch.from_numpy(~ex.mask[rows]), "task": torch.from_numpy(ex.task[rows])}


def validation_l1(model: ACT, ex: Examples, rows: np.ndarray, data: dict, batch: int) -> float:
    """Mean |error| of the z = 0 predictor over valid target elements (standardized actions)."""
    model.eval()
    err, n = 0.0, 0.0
    with torch.inference_mode():
        for i in range(0, len(rows), batch):
            sl = slice(i, i + batch)
            feats = torch.from_numpy(ex.features[rows[sl]].astype(np.float32))
            pred, _, _ = model(feats, data["proprio"][sl], data["task"][sl])
            keep = (~data["pad"][sl]).unsqueeze(-1).float()
            err += float(((pred - data["target"][sl]).abs() * keep).sum())
            n += float(keep.sum()) * pred.shape[-1]
    return err / n if n else float("nan")


def train_act(ex: Examples, partition: Partition, config: ACTConfig, tc: ACTTrainConfig, tasks: list[str],
              progress: Callable[[dict], None] | None = None) -> TrainedACT:
    """Train on partition.train, keep the epoch with the lowest validation L1 (the last without a val split)."""
    if tc.epochs < 1 or tc.batch_size < 1:
        raise ACTError(f"act: epochs and batch_size must be >= 1, got {tc.epochs}, {tc.batch_size}")
    if tuple(ex.features.shape[1:]) != (config.num_views, config.feature_dim, config.grid, config.grid):
        raise ACTError(f"act: features {tuple(ex.features.shape[1:])} do not match the config's "
                       f"[{config.num_views}, {config.feature_dim}, {config.grid}, {config.grid}]")
    if ex.target.shape[1:] != (config.chunk, config.action_dim):
        raise ACTError(f"act: targets {tuple(ex.target.shape[1:])}, expected [{config.chunk}, {config.action_dim}]")
    stats = compute_stats(ex, partition.train)              # training partition only (App. B)
    train_rows, val_rows = ex.rows(partition.train), ex.rows(partition.val)
    if tc.max_train_examples and len(train_rows) > tc.max_train_examples:
        pick = np.random.Generator(np.random.PCG64([tc.seed, 3])).choice(len(train_rows), tc.max_train_examples,
                                                                        replace=False)
        train_rows = train_rows[np.sort(pick)]
    train, val = _tensors(ex, train_rows, stats), _tensors(ex, val_rows, stats)
    steps = math.ceil(len(train_rows) / tc.batch_size)
    old = torch.get_num_threads()
    torch.set_num_threads(tc.threads)
    try:
        with torch.random.fork_rng(devices=[]), steady_heap():
            torch.manual_seed(tc.seed)
            model = ACT(config)
            order = np.random.Generator(np.random.PCG64([tc.seed, 2]))
            opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
            best, best_state, best_epoch, curves = math.inf, None, 0, []
            for epoch in range(1, tc.epochs + 1):
                t0 = time.perf_counter()
                model.train()
                sums, seen = np.zeros(3), 0
                perm = order.permutation(len(train_rows))
                for b in range(steps):
                    sl = perm[b * tc.batch_size:(b + 1) * tc.batch_size]
                    feats = torch.from_numpy(ex.features[train_rows[sl]].astype(np.float32))
                    pred, mu, log_var = model(feats, train["proprio"][sl], train["task"][sl], train["target"][sl],
                                              train["pad"][sl])
                    loss, l1, kl = act_loss(pred, train["target"][sl], train["pad"][sl], mu, log_var,
                                            config.kl_weight)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
                    opt.step()
                    sums += np.array([loss.item(), l1.item(), kl.item()]) * len(sl)
                    seen += len(sl)
                val_l1 = validation_l1(model, ex, val_rows, val, tc.eval_batch) if len(val_rows) else float("nan")
                mean = sums / max(seen, 1)
                row = {"epoch": epoch, "train_loss": float(mean[0]), "train_l1": float(mean[1]),
                       "train_kl": float(mean[2]), "val_l1": val_l1, "seconds": time.perf_counter() - t0}
                curves.append(row)
                if (len(val_rows) and val_l1 < best) or (not len(val_rows) and epoch == tc.epochs):
                    best, best_epoch = val_l1, epoch
                    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                if progress is not None:
                    progress({**row, "epochs": tc.epochs, "selected_epoch": best_epoch})
    finally:
        torch.set_num_threads(old)
    if best_state is None:       # validation never finite: keep the last epoch
        best_epoch, best_state = tc.epochs, {k: v.detach().clone() for k, v in model.state_dict().items()}
    return TrainedACT(config, stats, best_state, curves, best_epoch, partition, asdict(tc), list(tasks))


def save_act(directory, trained: TrainedACT) -> Path:
    """model.safetensors (float32 weights) + act.json (config, statistics, tasks, split, selection)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in sorted(trained.state_dict.items())}, str(d / WEIGHTS))
    meta = {"format": FORMAT, "enabled": True, "config": trained.config.to_dict(), "stats": trained.stats.to_dict(),
            "tasks": trained.tasks, "selected_epoch": trained.selected_epoch,
            "partition": trained.partition.to_dict() if trained.partition else None,
            "train_config": trained.train_config, "parameters": parameter_count(trained.build_model())}
    (d / META).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return d


def load_act(directory) -> TrainedACT:
    d = Path(directory)
    if not (d / WEIGHTS).is_file() or not (d / META).is_file():
        raise ACTError(f"{d}: expected {WEIGHTS} and {META} (an ACT checkpoint; is act.enabled true?)")
    meta = json.loads((d / META).read_text())
    if meta.get("format") != FORMAT:
        raise ACTError(f"{d / META}: format: expected {FORMAT!r}, got {meta.get('format')!r}")
    config = ACTConfig(**meta["config"])
    stats = NormStats.from_dict(meta["stats"], f"{d / META}: stats", config.action_dim, config.proprio_dim)
    part = Partition.from_dict(meta["partition"], f"{d / META}: partition") if meta.get("partition") else None
    return TrainedACT(config, stats, load_file(str(d / WEIGHTS)), [], int(meta["selected_epoch"]), part,
                      meta.get("train_config", {}), list(meta["tasks"]))


class ACTPolicy:
    """Batch-1 inference in FP32 with z = 0 (App. B): predict(features [V, C, g, g], state [Dp], task_index)
    -> denormalized chunk float32 [H, Da] (not clipped, gripper not binarized)."""

    def __init__(self, trained: TrainedACT, threads: int = 1):
        self.config, self.tasks, self.threads = trained.config, trained.tasks, int(threads)
        self.model = trained.build_model()
        s = trained.stats.arrays()
        self.p_mean, self.p_std = s["proprio_mean"], s["proprio_std"]
        self.a_mean, self.a_std = s["action_mean"], s["action_std"]

    def predict(self, features, state, task_index: int) -> np.ndarray:
        c = self.config
        if not 0 <= int(task_index) < c.num_tasks:
            raise ACTError(f"task_index {task_index} outside [0, {c.num_tasks})")
        feats = torch.from_numpy(np.asarray(features, np.float32)[None])
        p = (np.asarray(state, np.float32).reshape(1, -1) - self.p_mean) / self.p_std
        if torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        with torch.inference_mode():
            out, _, _ = self.model(feats, torch.from_numpy(p.astype(np.float32)),
                                   torch.tensor([int(task_index)], dtype=torch.long))
        return (out[0].numpy() * self.a_std + self.a_mean).astype(np.float32)


def config_for(size: str, ex: Examples, num_tasks: int, kl_weight: float = 10.0) -> ACTConfig:
    """The `size` preset ('reduced' | 'paper', ulap.baselines.act.model.SIZES) shaped to the examples: H, D_a,
    D_p, views and the frozen features' width and grid."""
    _, views, channels, grid, _ = ex.features.shape
    return ACTConfig.sized(size, chunk=int(ex.target.shape[1]), action_dim=int(ex.target.shape[2]),
                           proprio_dim=int(ex.proprio.shape[1]), num_views=int(views), feature_dim=int(channels),
                           grid=int(grid), num_tasks=int(num_tasks), kl_weight=float(kl_weight))
