"""Training one ULAP predictor by the paper's recipe (App. B "Training").

Smooth-L1 (beta 1) on training-set-standardized actions; AdamW (lr 6e-4, weight decay 0.05 on all
parameters); batch 96; linear warmup then cosine decay per step (8 warmup epochs of 120 in the paper,
proportional here); device "auto" trains on CUDA when available (bf16 autocast, as the paper) and
otherwise on the CPU in FP32, or under bf16 autocast with cpu_bf16 (faster only on a CPU with native
bf16: measured 2.3x the FP32 step on AVX-512 BF16, ~9x slower on AVX2 alone); the device used is recorded in the
member's train_config ("cpu" on a CPU-only machine, so those checkpoints keep their bytes);
checkpoint selection by validation macro-task standardized RMSE, without refitting.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from ulap.predictor.device import DeviceError, resolve_device
from ulap.predictor.model import ULAP, ULAPConfig
from ulap.training.checkpoint import CURVE_COLUMNS, TrainedMember, TrainingError
from ulap.training.dataset import Examples, NormStats, Partition, compute_stats
from ulap.training.heap import mmap_blocks, release_free, steady_heap

__all__ = ["CURVE_COLUMNS", "TrainConfig", "TrainingError", "check_examples", "lr_at", "masked_smooth_l1",
           "resolve_device", "train_member"]


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 120
    warmup_epochs: float | None = None   # None: 8/120 of the epochs (App. B), proportional
    batch_size: int = 96
    lr: float = 6e-4
    weight_decay: float = 0.05
    beta: float = 1.0                    # Smooth-L1 beta
    seed: int = 0
    threads: int = 2
    device: str = "auto"                 # "auto": CUDA when torch.cuda.is_available(), else CPU; or "cpu" / "cuda[:N]"
    eval_batch: int = 256
    micro_batch: int | None = None       # None: each batch in one pass; else gradients accumulated over
                                         # passes of at most this many samples (the same loss, less memory)
    cpu_bf16: bool = False               # bf16 autocast on the CPU as on CUDA: faster only where the CPU has
                                         # native bf16 (AVX-512 BF16, AMX), far slower without

    def resolved_warmup(self) -> float:
        return self.epochs * 8 / 120 if self.warmup_epochs is None else float(self.warmup_epochs)


def check_examples(examples: Examples, c: ULAPConfig) -> None:
    """Shapes of the examples against the model config; one-line errors."""
    fshape = tuple(examples.features.shape[1:])
    if len(fshape) != 4 or fshape[1] != c.feature_dim:
        raise TrainingError(f"feature width mismatch: examples have features {fshape} [V, C, g, g], "
                            f"the model expects C = feature_dim = {c.feature_dim}")
    if fshape != (c.num_views, c.feature_dim, c.grid, c.grid):
        raise TrainingError(f"features {fshape} do not match the model's [{c.num_views}, {c.feature_dim}, "
                            f"{c.grid}, {c.grid}]")
    if tuple(examples.history.shape[1:]) != (c.horizon, c.action_dim):
        raise TrainingError(f"history {tuple(examples.history.shape[1:])} does not match the model's "
                            f"[{c.horizon}, {c.action_dim}]")
    if examples.proprio.shape[1] != c.proprio_dim:
        raise TrainingError(f"proprio width {examples.proprio.shape[1]} != model proprio_dim {c.proprio_dim}")
    if len(examples) and int(examples.task.max()) >= c.num_tasks:
        raise TrainingError(f"task index {int(examples.task.max())} >= model num_tasks {c.num_tasks}")


def _standardize(examples: Examples, rows: np.ndarray, stats: NormStats) -> dict[str, torch.Tensor]:
    s = stats.arrays()
    return {
        "proprio": torch.from_numpy((examples.proprio[rows] - s["proprio_mean"]) / s["proprio_std"]),
        "history": torch.from_numpy((examples.history[rows] - s["history_mean"]) / s["history_std"]),
        "target": torch.from_numpy((examples.target[rows] - s["action_mean"]) / s["action_std"]),
        "mask": torch.from_numpy(examples.mask[rows]),
        "task": torch.from_numpy(examples.task[rows]),
    }


def _smooth_l1_sum(pred, target, mask, beta: float) -> torch.Tensor:
    return (F.smooth_l1_loss(pred, target, reduction="none", beta=beta) * mask.unsqueeze(-1)).sum()


def masked_smooth_l1(pred, target, mask, beta: float) -> torch.Tensor:
    return _smooth_l1_sum(pred, target, mask, beta) / (mask.sum() * pred.shape[-1]).clamp_min(1)


def lr_at(step: int, total_steps: int, warmup_steps: int, lr: float) -> float:
    """Linear warmup then cosine decay to 0 (App. B)."""
    if step < warmup_steps:
        return lr * (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    return lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup_steps) / span)))


def evaluate(model: ULAP, examples: Examples, rows: np.ndarray, data: dict, beta: float, batch: int,
             device: str = "cpu") -> tuple[float, float, dict[int, float]]:
    """(val loss, macro-task standardized RMSE, per-task RMSE) over `rows`, FP32, eval mode."""
    model.eval()
    sq = torch.zeros(len(rows), dtype=torch.float64)
    cnt = torch.zeros(len(rows), dtype=torch.float64)
    loss_sum, n_valid = 0.0, 0.0
    with torch.inference_mode():
        for i in range(0, len(rows), batch):
            sl = slice(i, i + batch)
            feats = torch.from_numpy(examples.features[rows[sl]]).to(device).float()
            pred, _ = model(feats, data["proprio"][sl].to(device), data["history"][sl].to(device),
                            data["task"][sl].to(device))
            pred = pred.float().cpu()
            m = data["mask"][sl].unsqueeze(-1).float()
            err = (pred - data["target"][sl]) ** 2 * m
            sq[sl] = err.sum((1, 2)).double()
            cnt[sl] = (m.sum((1, 2)) * pred.shape[-1]).double()
            loss_sum += float((F.smooth_l1_loss(pred, data["target"][sl], reduction="none", beta=beta) * m).sum())
            n_valid += float(m.sum()) * pred.shape[-1]
    tasks = data["task"].numpy()
    per_task = {int(t): math.sqrt(float(sq[tasks == t].sum() / cnt[tasks == t].sum().clamp_min(1)))
                for t in np.unique(tasks)}
    macro = float(np.mean(list(per_task.values()))) if per_task else float("nan")
    return loss_sum / max(n_valid, 1.0), macro, per_task


def _batch_backward(model: ULAP, feats: torch.Tensor, train: dict, sl: np.ndarray, tc: TrainConfig, device: str,
                    use_bf16: bool) -> torch.Tensor:
    """The batch's loss (masked Smooth-L1 over all its valid action entries), its gradients accumulated
    into the parameters. With tc.micro_batch below the batch, the forward and backward passes run over
    slices of at most that many samples, each slice's summed loss divided by the whole batch's count:
    the same loss and gradients up to float rounding, with activations held for one slice at a time
    (the dropout masks are drawn per slice, so the numbers differ from one pass)."""

    def forward(part):
        with torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=use_bf16):
            pred, _ = model(feats[part], train["proprio"][sl[part]].to(device), train["history"][sl[part]].to(device),
                            train["task"][sl[part]].to(device))
        return pred.float()

    target, mask = train["target"][sl].to(device), train["mask"][sl].to(device)
    if tc.micro_batch is None or tc.micro_batch >= len(sl):
        loss = masked_smooth_l1(forward(slice(None)), target, mask, tc.beta)
        loss.backward()
        return loss
    count = (mask.sum() * target.shape[-1]).clamp_min(1)
    total = torch.zeros((), device=count.device)
    for i in range(0, len(sl), tc.micro_batch):
        part = slice(i, i + tc.micro_batch)
        loss = _smooth_l1_sum(forward(part), target[part], mask[part], tc.beta) / count
        loss.backward()
        total += loss.detach()
    return total


def _train_epoch(model: ULAP, opt, examples: Examples, train_rows: np.ndarray, train: dict, perm: np.ndarray,
                 lrs: list[float], tc: TrainConfig, device: str, use_bf16: bool) -> tuple[float, int]:
    """One pass over the training rows in the order `perm`, batch b at learning rate lrs[b] (App. B:
    AdamW, smooth-L1 on standardized actions, bf16 autocast only on CUDA); (summed loss, samples seen)."""
    loss_sum, seen = 0.0, 0
    for b, lr in enumerate(lrs):
        sl = perm[b * tc.batch_size:(b + 1) * tc.batch_size]
        for group in opt.param_groups:
            group["lr"] = lr
        feats = torch.from_numpy(examples.features[train_rows[sl]]).to(device).float()
        opt.zero_grad(set_to_none=True)
        loss = _batch_backward(model, feats, train, sl, tc, device, use_bf16)
        opt.step()
        loss_sum += loss.item() * len(sl)
        seen += len(sl)
    return loss_sum, seen


def _recorded(tc: TrainConfig, device: str) -> dict:
    """The member's train_config: every field and the device used; micro_batch and cpu_bf16 only when
    set, so a member trained without them keeps the bytes it had before the options existed."""
    out = {**asdict(tc), "device": device}
    for name, unset in (("micro_batch", None), ("cpu_bf16", False)):
        if out[name] == unset:
            del out[name]
    return out


def train_member(examples: Examples, partition: Partition, model_config: ULAPConfig,
                 train_config: TrainConfig, progress: Callable[[dict], None] | None = None) -> TrainedMember:
    """Train one predictor on `partition.train`, select the epoch with the lowest validation macro-task
    standardized RMSE (the last epoch if the validation split is empty)."""
    c, tc = model_config, train_config
    check_examples(examples, c)
    if tc.epochs < 1 or tc.batch_size < 1:
        raise TrainingError(f"epochs and batch_size must be >= 1, got {tc.epochs}, {tc.batch_size}")
    if tc.micro_batch is not None and tc.micro_batch < 1:
        raise TrainingError(f"micro_batch must be >= 1 or None, got {tc.micro_batch}")
    stats = compute_stats(examples, partition.train)      # training partition only (App. B)
    train_rows, val_rows = examples.rows(partition.train), examples.rows(partition.val)
    train, val = _standardize(examples, train_rows, stats), _standardize(examples, val_rows, stats)
    try:
        device = resolve_device(tc.device)
    except DeviceError as exc:
        raise TrainingError(str(exc)) from None
    use_bf16 = device.startswith("cuda") or tc.cpu_bf16  # bf16 autocast as the paper (App. B); CPU: opt-in
    steps_per_epoch = math.ceil(len(train_rows) / tc.batch_size)
    total_steps = steps_per_epoch * tc.epochs
    warmup_steps = max(1, round(tc.resolved_warmup() * steps_per_epoch))
    old_threads = torch.get_num_threads()
    torch.set_num_threads(tc.threads)
    try:
        with torch.random.fork_rng(devices=[]), steady_heap():
            torch.manual_seed(tc.seed)
            model = ULAP(c).to(device)
            model.set_dropout_rng(np.random.Generator(np.random.PCG64([tc.seed, 1])))
            order_rng = np.random.Generator(np.random.PCG64([tc.seed, 2]))
            opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
            best, best_state, best_epoch, curves, step = math.inf, None, 0, [], 0
            for epoch in range(1, tc.epochs + 1):
                t0 = time.perf_counter()
                model.train()
                perm = order_rng.permutation(len(train_rows))
                lrs = [lr_at(step + b, total_steps, warmup_steps, tc.lr) for b in range(steps_per_epoch)]
                loss_sum, seen = _train_epoch(model, opt, examples, train_rows, train, perm, lrs, tc, device, use_bf16)
                step += steps_per_epoch
                train_loss = loss_sum / max(seen, 1)
                train_seconds = time.perf_counter() - t0
                release_free()   # freed pages back between passes whose blocks differ in size (heap.py)
                if len(val_rows):
                    with mmap_blocks():   # batch-256 blocks stay out of the training's heap (heap.py)
                        val_loss, macro, _ = evaluate(model, examples, val_rows, val, tc.beta, tc.eval_batch, device)
                    release_free()
                else:
                    val_loss, macro = float("nan"), float("nan")
                seconds = time.perf_counter() - t0
                row = {"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "val_macro_rmse": macro,
                       "lr": opt.param_groups[0]["lr"], "seconds": seconds,
                       "samples_per_s": seen / max(train_seconds, 1e-9)}
                curves.append(row)
                if (len(val_rows) and macro < best) or (not len(val_rows) and epoch == tc.epochs):
                    best, best_epoch = macro, epoch
                    best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
                if progress is not None:
                    progress({**row, "epochs": tc.epochs, "selected_epoch": best_epoch})
    finally:
        torch.set_num_threads(old_threads)
    if best_state is None:  # validation never finite: keep the last epoch
        best_epoch = tc.epochs
        best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    return TrainedMember(config=c, stats=stats, state_dict=best_state, curves=curves, selected_epoch=best_epoch,
                         partition=partition, train_config=_recorded(tc, device))
