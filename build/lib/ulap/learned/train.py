"""Behaviour cloning of the learned base on the teachers' demonstrations, and its checkpoint.

Two architectures (base.architecture): "mlp" (default, ulap/learned/model.py, trained here) and
"act" (the ACT-style CVAE transformer of ulap/baselines/act at base.size, trained by its loop).
Examples are the training corpus's (ulap.training.dataset.build_examples) with the base's own chunk
length as the horizon and `pad_history=True`: the base acts from step 0 on, so frames before a full
chunk of history count too (the base never reads the history; ACT's inputs are the current views'
frozen features, proprioception and the task). Targets past the episode end are masked. Episode split:
85/15 train/validation by episode (no test split: the base is judged closed loop), selection by the lowest validation L1 of the deployed
predictor, as the ACT baseline's (ulap/baselines/act/train.py). Loss: L1 on standardized actions over the
valid target steps (ACT's reconstruction term); AdamW with a cosine learning-rate decay over the epochs.

Checkpoint directory: `base.json` (format, architecture, network config, statistics, the frozen encoder
the features came from, tasks, what it was trained on) and the float32 weights: `model.safetensors`
(mlp) or `model/` (act, ulap.baselines.act.train.save_act's format).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import math
import time

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ulap.baselines.act.model import parameter_count
from ulap.baselines.act.train import ACTPolicy, ACTTrainConfig, TrainedACT, load_act, save_act, train_act
from ulap.learned.config import ARCHITECTURES, BaseError, BaseTrainSettings, base_config
from ulap.learned.model import ChunkMLP, ChunkMLPConfig
from ulap.training.dataset import Examples, NormStats, Partition, compute_stats, split_episodes
from ulap.training.heap import steady_heap

FORMAT = "ulap.learned_base.v1"
SPLIT = (0.85, 0.15, 0.0)    # train / val / test by episode: the base has no held-out test use
META, WEIGHTS, MODEL_DIR = "base.json", "model.safetensors", "model"
CURVE_COLUMNS = ["epoch", "train_l1", "val_l1", "lr", "seconds"]


@dataclass
class TrainedBase:
    architecture: str
    config: object                 # ChunkMLPConfig | ACTConfig
    stats: NormStats
    state_dict: dict
    tasks: list
    curves: list = field(default_factory=list)
    selected_epoch: int = 0
    partition: Partition | None = None

    def build_model(self) -> torch.nn.Module:
        model = ChunkMLP(self.config) if self.architecture == "mlp" else self._act().build_model()
        if self.architecture == "mlp":
            model.load_state_dict(self.state_dict)
        return model.eval()

    def _act(self) -> TrainedACT:
        return TrainedACT(self.config, self.stats, self.state_dict, [], self.selected_epoch, self.partition, {},
                          list(self.tasks))

    def parameters(self) -> int:
        return parameter_count(self.build_model())

    @property
    def chunk(self) -> int:
        return int(self.config.chunk)


def _shape(ex: Examples, num_tasks: int) -> dict:
    _, views, channels, grid, _ = ex.features.shape
    return {"chunk": int(ex.target.shape[1]), "action_dim": int(ex.target.shape[2]),
            "proprio_dim": int(ex.proprio.shape[1]), "num_views": int(views), "feature_dim": int(channels),
            "grid": int(grid), "num_tasks": int(num_tasks)}


def train_base(ex: Examples, architecture: str, size: str, settings: BaseTrainSettings, tasks: list[str],
               split_seed: int = 0, progress: Callable[[dict], None] | None = None) -> TrainedBase:
    """Train the base on `ex` (targets [N, chunk, Da]); returns the validation-selected checkpoint."""
    if architecture not in ARCHITECTURES:
        raise BaseError(f"base.architecture: expected one of {list(ARCHITECTURES)}, got {architecture!r}")
    if not len(ex):
        raise BaseError("base: no training examples (no successful demonstration?)")
    part = split_episodes(ex.episode_task_map(), split_seed, SPLIT)
    shape = _shape(ex, len(tasks))
    if architecture == "act":
        config = base_config(size, kl_weight=settings.kl_weight, **shape)
        tc = ACTTrainConfig(epochs=settings.epochs, batch_size=settings.batch_size, lr=settings.lr,
                            weight_decay=settings.weight_decay, seed=settings.seed, threads=settings.threads,
                            max_train_examples=settings.max_train_examples)
        t = train_act(ex, part, config, tc, list(tasks), progress)
        curves = [{"epoch": r["epoch"], "train_l1": r["train_l1"], "val_l1": r["val_l1"], "lr": settings.lr,
                   "seconds": r["seconds"]} for r in t.curves]
        return TrainedBase("act", config, t.stats, t.state_dict, list(tasks), curves, t.selected_epoch, part)
    config = ChunkMLPConfig(**shape, **ARCHITECTURES["mlp"][size])
    return _train_mlp(ex, part, config, settings, list(tasks), progress)


def _standardized(ex: Examples, rows: np.ndarray, stats: NormStats) -> dict[str, torch.Tensor]:
    s = stats.arrays()
    return {"proprio": torch.from_numpy(((ex.proprio[rows] - s["proprio_mean"]) / s["proprio_std"]).astype(np.float32)),
            "target": torch.from_numpy(((ex.target[rows] - s["action_mean"]) / s["action_std"]).astype(np.float32)),
            "keep": torch.from_numpy(ex.mask[rows].astype(np.float32)), "task": torch.from_numpy(ex.task[rows])}


def masked_l1(pred: torch.Tensor, target: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Mean |error| over the valid target steps (every action dim of a step inside the episode)."""
    k = keep.unsqueeze(-1)
    return ((pred - target).abs() * k).sum() / (k.sum() * pred.shape[-1]).clamp_min(1.0)


def _validation_l1(model, ex: Examples, rows: np.ndarray, data: dict, batch: int = 256) -> float:
    model.eval()
    err, n = 0.0, 0.0
    with torch.inference_mode():
        for i in range(0, len(rows), batch):
            sl = slice(i, i + batch)
            pred = model(torch.from_numpy(ex.features[rows[sl]].astype(np.float32)), data["proprio"][sl],
                         data["task"][sl])
            k = data["keep"][sl].unsqueeze(-1)
            err += float(((pred - data["target"][sl]).abs() * k).sum())
            n += float(k.sum()) * pred.shape[-1]
    return err / n if n else float("nan")


def _train_mlp(ex: Examples, part: Partition, config: ChunkMLPConfig, st: BaseTrainSettings, tasks: list[str],
               progress) -> TrainedBase:
    if st.epochs < 1 or st.batch_size < 1:
        raise BaseError(f"base: epochs and batch_size must be >= 1, got {st.epochs}, {st.batch_size}")
    stats = compute_stats(ex, part.train)            # training partition only (App. B)
    train_rows, val_rows = ex.rows(part.train), ex.rows(part.val)
    if st.max_train_examples and len(train_rows) > st.max_train_examples:
        pick = np.random.Generator(np.random.PCG64([st.seed, 3])).choice(len(train_rows), st.max_train_examples,
                                                                        replace=False)
        train_rows = train_rows[np.sort(pick)]
    train, val = _standardized(ex, train_rows, stats), _standardized(ex, val_rows, stats)
    steps = math.ceil(len(train_rows) / st.batch_size)
    old = torch.get_num_threads()
    torch.set_num_threads(st.threads)
    try:
        with torch.random.fork_rng(devices=[]), steady_heap():
            torch.manual_seed(st.seed)
            model = ChunkMLP(config)
            order = np.random.Generator(np.random.PCG64([st.seed, 2]))
            opt = torch.optim.AdamW(model.parameters(), lr=st.lr, weight_decay=st.weight_decay)
            best, best_state, best_epoch, curves = math.inf, None, 0, []
            for epoch in range(1, st.epochs + 1):
                t0 = time.perf_counter()
                lr = 0.5 * st.lr * (1 + math.cos(math.pi * (epoch - 1) / st.epochs))   # cosine decay per epoch
                for g in opt.param_groups:
                    g["lr"] = lr
                model.train()
                total, seen = 0.0, 0
                perm = order.permutation(len(train_rows))
                for b in range(steps):
                    sl = perm[b * st.batch_size:(b + 1) * st.batch_size]
                    feats = torch.from_numpy(ex.features[train_rows[sl]].astype(np.float32))
                    loss = masked_l1(model(feats, train["proprio"][sl], train["task"][sl]), train["target"][sl],
                                     train["keep"][sl])
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                    opt.step()
                    total += loss.item() * len(sl)
                    seen += len(sl)
                val_l1 = _validation_l1(model, ex, val_rows, val) if len(val_rows) else float("nan")
                row = {"epoch": epoch, "train_l1": total / max(seen, 1), "val_l1": val_l1, "lr": lr,
                       "seconds": time.perf_counter() - t0}
                curves.append(row)
                if (len(val_rows) and val_l1 < best) or (not len(val_rows) and epoch == st.epochs):
                    best, best_epoch = val_l1, epoch
                    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                if progress is not None:
                    progress({**row, "epochs": st.epochs, "selected_epoch": best_epoch})
    finally:
        torch.set_num_threads(old)
    if best_state is None:        # validation never finite: keep the last epoch
        best_epoch, best_state = st.epochs, {k: v.detach().clone() for k, v in model.state_dict().items()}
    return TrainedBase("mlp", config, stats, best_state, tasks, curves, best_epoch, part)


def save_base(directory, trained: TrainedBase, *, encoder: dict, benchmark: str, extra: dict | None = None) -> Path:
    """base.json + the weights (module docstring); `encoder` = {encoder, grid, backend, theia_path}."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    if trained.architecture == "act":
        save_act(d / MODEL_DIR, trained._act())
    else:
        save_file({k: v.contiguous() for k, v in sorted(trained.state_dict.items())}, str(d / WEIGHTS))
    meta = {"format": FORMAT, "enabled": True, "architecture": trained.architecture, "benchmark": benchmark,
            "chunk": trained.chunk, "tasks": list(trained.tasks), "parameters": trained.parameters(),
            "config": trained.config.to_dict(), "stats": trained.stats.to_dict(),
            "selected_epoch": trained.selected_epoch,
            "partition": trained.partition.to_dict() if trained.partition else None,
            "encoder": {k: encoder[k] for k in ("encoder", "grid", "backend", "theia_path")}, **(extra or {})}
    (d / META).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return d


def read_meta(directory) -> dict:
    path = Path(directory) / META
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise BaseError(f"{path}: missing (not a learned-base checkpoint)") from None
    except json.JSONDecodeError as e:
        raise BaseError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise BaseError(f"{path}: format: expected {FORMAT!r}, got {got!r}")
    return meta


@dataclass(frozen=True)
class BaseCheckpoint:
    """A loaded base and the frozen encoder its features came from."""
    directory: Path
    trained: TrainedBase
    encoder: str
    grid: int
    backend: str
    theia_path: str
    benchmark: str

    @property
    def chunk(self) -> int:
        return self.trained.chunk

    @property
    def tasks(self) -> list[str]:
        return list(self.trained.tasks)

    def parameters(self) -> int:
        return self.trained.parameters()


def _load_problem(e: BaseException) -> str:
    """One line of a loading error: torch's load_state_dict heads its list of problems with a generic
    "Error(s) in loading state_dict for X:" line, so the first problem is shown instead."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    if len(lines) > 1 and lines[0].startswith("Error(s) in loading"):
        return lines[1]
    return lines[0] if lines else type(e).__name__


def load_base(directory) -> BaseCheckpoint:
    d = Path(directory)
    meta = read_meta(d)
    where = d / META
    if not meta.get("enabled"):
        raise BaseError(f"{where}: enabled: expected true (this chain trains no learned base; "
                        f"set collect.policy = \"learned\")")
    enc = meta.get("encoder")
    if not isinstance(enc, dict) or not {"encoder", "grid", "backend"} <= set(enc):
        raise BaseError(f"{where}: encoder: expected {{encoder, grid, backend, theia_path}}, got {enc!r}")
    arch = meta.get("architecture")
    if arch not in ARCHITECTURES:
        raise BaseError(f"{where}: architecture: expected one of {list(ARCHITECTURES)}, got {arch!r}")
    if arch == "act":
        # ACT's own loader raises ACTError / KeyError / TypeError, and its weights are only checked
        # against the config when the network is built: both become this checkpoint's one-line BaseError.
        try:
            t = load_act(d / MODEL_DIR)
            t.build_model()
        except RuntimeError as e:
            raise BaseError(f"{d / MODEL_DIR}: weights do not fit its config ({_load_problem(e)})") from None
        except (ValueError, KeyError, TypeError) as e:
            raise BaseError(f"{d / MODEL_DIR}: {_load_problem(e)}") from None
        trained = TrainedBase("act", t.config, t.stats, t.state_dict, t.tasks, [], t.selected_epoch, t.partition)
    else:
        try:
            config = ChunkMLPConfig(**meta["config"])
        except (TypeError, ValueError, KeyError) as e:
            raise BaseError(f"{where}: config: {e}") from None
        try:
            stats = NormStats.from_dict(meta.get("stats"), f"{where}: stats", config.action_dim, config.proprio_dim)
        except ValueError as e:
            raise BaseError(str(e)) from None
        if not (d / WEIGHTS).is_file():
            raise BaseError(f"{d / WEIGHTS}: missing (the base's weights)")
        trained = TrainedBase("mlp", config, stats, load_file(str(d / WEIGHTS)), list(meta.get("tasks", [])), [],
                              int(meta.get("selected_epoch", 0)))
        try:
            trained.build_model()
        except RuntimeError as e:
            raise BaseError(f"{d / WEIGHTS}: weights do not fit {where}'s config ({_load_problem(e)})") from None
    if trained.chunk != meta.get("chunk") or trained.tasks != meta.get("tasks"):
        raise BaseError(f"{where}: chunk / tasks differ from the weights' config")
    if len(trained.tasks) != trained.config.num_tasks:     # task ids index the network's task embedding
        raise BaseError(f"{where}: tasks: {len(trained.tasks)} listed, the network embeds "
                        f"{trained.config.num_tasks}")
    return BaseCheckpoint(d, trained, str(enc["encoder"]), int(enc["grid"]), str(enc["backend"]),
                          str(enc.get("theia_path") or ""), str(meta.get("benchmark", "")))


class MLPPolicy:
    """Batch-1 inference in FP32: predict(features [V, C, g, g], state [Dp], task_index) -> denormalized
    chunk float32 [H, Da] (not clipped, gripper not binarized), as ACTPolicy."""

    def __init__(self, trained: TrainedBase, threads: int = 1):
        self.config, self.threads = trained.config, int(threads)
        self.model = trained.build_model()
        s = trained.stats.arrays()
        self.p_mean, self.p_std, self.a_mean, self.a_std = (s["proprio_mean"], s["proprio_std"], s["action_mean"],
                                                            s["action_std"])

    def predict(self, features, state, task_index: int) -> np.ndarray:
        feats = torch.from_numpy(np.asarray(features, np.float32)[None])
        p = ((np.asarray(state, np.float32).reshape(1, -1) - self.p_mean) / self.p_std).astype(np.float32)
        if torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        with torch.inference_mode():
            out = self.model(feats, torch.from_numpy(p), torch.tensor([int(task_index)], dtype=torch.long))
        return (out[0].numpy() * self.a_std + self.a_mean).astype(np.float32)


def inference_net(trained: TrainedBase, threads: int = 1):
    """The architecture's batch-1 predictor: predict(features, state, task_index) -> [H, Da]."""
    if trained.architecture == "act":
        return ACTPolicy(trained._act(), threads=threads)
    return MLPPolicy(trained, threads=threads)
