"""Training jobs: for the `train` stage, examples from cached features, one ensemble member per job, and
the embeddings that calibrate the App. D risk score; for the `base` stage, the learned base's behaviour
cloning; for the `act` stage, the ACT baseline."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from ulap.baselines.act.train import ACTTrainConfig, config_for, train_act
from ulap.control.risk import EmbeddingRisk
from ulap.learned.config import BaseTrainSettings
from ulap.learned.train import train_base
from ulap.predictor.device import torch_threads
from ulap.predictor.ensemble import Ensemble
from ulap.predictor.model import ULAPConfig
from ulap.training.dataset import Partition, build_examples, compute_stats, member_partitions
from ulap.training.heap import mmap_blocks
from ulap.training.trainer import TrainConfig, train_member


def load_feature_episodes(feature_dir: str, rows: list[dict], tasks: list[str]) -> list[dict]:
    out = []
    for r in rows:
        arrays = load_file(str(Path(feature_dir) / r["file"]))
        out.append({"episode_id": r["init_id"], "task_index": tasks.index(r["task"]), "success": True,
                    "frame_steps": arrays["frame_steps"], "features": arrays["features"],
                    "state": arrays["state"], "actions": arrays["actions"]})
    return out


def examples_for(job: dict):
    episodes = load_feature_episodes(job["feature_dir"], job["rows"], job["tasks"])
    return build_examples(episodes, job["horizon"], job["stride"])


def model_config(job: dict, ex) -> ULAPConfig:
    """The predictor's shape from the examples (paper §3): D_a = executed-action width, D_p = proprio width,
    views and feature width of the cached features (robosuite: 7, 8, 2, 192); job["model"] (manifest
    [train.model]) switches the input ablations of the paper's App. "Ablation studies" (state_mlp,
    history); the grid comes from encode.grid."""
    options = job.get("model") or {}
    _, views, feature_dim, _, _ = ex.features.shape
    return ULAPConfig(horizon=job["horizon"], action_dim=int(ex.history.shape[2]), proprio_dim=int(ex.proprio.shape[1]),
                      num_views=int(views), grid=job["grid"], num_tasks=len(job["tasks"]), feature_dim=int(feature_dim),
                      state_mlp=bool(options.get("state_mlp", True)), history=bool(options.get("history", True)))


def train_job(job: dict) -> dict:
    """Train member `job['member']` on its partition; returns what save_member needs, as plain data. With
    job["risk_bank"] the App. D embedding-risk bank of the trained member comes back too (arrays, meta,
    k), computed here at the member's thread count rather than in the stage's process."""

    ex = examples_for(job)
    part = Partition.from_dict(job["partition"])
    tc = TrainConfig(epochs=job["epochs"], warmup_epochs=job["warmup_epochs"], batch_size=job["batch_size"],
                     lr=job["lr"], weight_decay=job["weight_decay"], seed=job["seed"], threads=job["threads"],
                     micro_batch=job.get("micro_batch"), cpu_bf16=bool(job.get("cpu_bf16", False)))

    def progress(row):
        print(f"[train: member {job['member']}] epoch {row['epoch']}/{row['epochs']} loss {row['train_loss']:.4f} "
              f"val rmse {row['val_macro_rmse']:.4f} ({row['samples_per_s']:.0f} samples/s, "
              f"selected {row['selected_epoch']})", file=sys.stderr, flush=True)

    member = train_member(ex, part, model_config(job, ex), tc, progress=progress)
    out = {"member": member, "examples": len(ex), "stats": compute_stats(ex, part.train).to_dict()}
    if job.get("risk_bank"):
        with torch_threads(tc.threads), mmap_blocks():   # its batch-256 blocks go back when freed (heap.py)
            risk, k_nn = fit_risk_bank(member, ex, part, job["tasks"])
        out["risk"] = (risk.to_arrays() if risk is not None else None, k_nn)
    return out


def embeddings(member, ex, rows: np.ndarray, batch: int = 256) -> np.ndarray:
    """Unit-norm fusion embeddings [N, fusion_dim] (256; 128 without the state MLP) of member on the
    given example rows (App. D risk)."""

    ens = Ensemble([member], binarize=False)
    out = []
    for i in range(0, len(rows), batch):
        r = rows[i:i + batch]
        _, emb = ens.predict(ex.features[r].astype(np.float32), ex.proprio[r], ex.history[r], ex.task[r])
        out.append(emb[0])
    return np.concatenate(out) if out else np.zeros((0, member.config.fusion_dim), np.float32)


def fit_risk_bank(member, ex, partition: Partition, tasks: list[str], k: int = 32):
    """App. D embedding risk: the member's training embeddings per task as the bank, its validation
    embeddings to calibrate the CDF. Returns (risk, k used) or (None, 0) when no task has both."""
    bank, calib = {}, {}
    for t, name in enumerate(tasks):
        tr = [i for i in ex.rows(partition.train) if ex.task[i] == t]
        va = [i for i in ex.rows(partition.val) if ex.task[i] == t]
        if tr and va:
            bank[name] = embeddings(member, ex, np.asarray(tr))
            calib[name] = embeddings(member, ex, np.asarray(va))
    if not bank:
        return None, 0
    k_nn = min([k] + [len(v) for v in bank.values()])  # paper: k = 32; smaller only for tiny profiles
    return EmbeddingRisk().fit(bank, calib, k=k_nn), k_nn


def train_base_job(job: dict) -> dict:
    """Behaviour-clone a chain's learned base (ulap/learned) on the demonstration features under
    job["feature_dir"] (FEATURES rows job["rows"]), in a worker; returns the trained base, the time its
    training took, and the example counts and training-partition statistics recomputed from the
    examples (what the stage checks against the saved checkpoint)."""
    episodes = load_feature_episodes(job["feature_dir"], job["rows"], job["tasks"])
    ex = build_examples(episodes, job["chunk"], job["stride"], pad_history=True)
    del episodes
    settings = BaseTrainSettings(**job["settings"])

    def progress(row):
        print(f"[base] epoch {row['epoch']}/{row['epochs']} train l1 {row['train_l1']:.4f} val l1 {row['val_l1']:.4f} "
              f"({row['seconds']:.0f} s) selected {row['selected_epoch']}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    trained = train_base(ex, job["architecture"], job["size"], settings, job["tasks"], progress=progress)
    seconds = time.perf_counter() - t0
    part = trained.partition
    return {"trained": trained, "seconds": seconds, "stats": compute_stats(ex, part.train).to_dict(),
            "examples": {"train": int(len(ex.rows(part.train))), "val": int(len(ex.rows(part.val)))}}


def train_act_job(job: dict) -> dict:
    """Train the ACT baseline (App. B) on the features under job["feature_dir"] (FEATURES rows job["rows"]),
    in a worker: ULAP's episode split (member 0's partition of job["split_seed"]), job["act"] the
    manifest's [act] table. Returns the trained ACT, its training time, and the training-partition
    statistics and example counts recomputed from the examples (what the stage checks against the
    saved checkpoint)."""
    a = job["act"]
    ex = examples_for(job)
    part = member_partitions(ex.episode_task_map(), job["split_seed"], [0])[0]
    config = config_for(a["size"], ex, len(job["tasks"]), a["kl_weight"])
    tc = ACTTrainConfig(epochs=a["epochs"], batch_size=a["batch_size"], lr=a["lr"], weight_decay=a["weight_decay"],
                        seed=a["seed"], threads=a["threads"], max_train_examples=a["max_train_examples"])

    def progress(row):
        print(f"[act] epoch {row['epoch']}/{row['epochs']} loss {row['train_loss']:.4f} (l1 {row['train_l1']:.4f} "
              f"kl {row['train_kl']:.4f}) val l1 {row['val_l1']:.4f} selected {row['selected_epoch']}",
              file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    trained = train_act(ex, part, config, tc, job["tasks"], progress)
    seconds = time.perf_counter() - t0
    return {"trained": trained, "seconds": seconds, "stats": compute_stats(ex, part.train).to_dict(),
            "examples": {"train": int(len(ex.rows(part.train))), "val": int(len(ex.rows(part.val)))}}
