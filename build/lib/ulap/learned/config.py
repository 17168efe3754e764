"""Size presets of the learned base policy and the settings its trainer reads."""
from __future__ import annotations

from dataclasses import asdict, dataclass

from ulap.baselines.act.model import REDUCED_SIZE, ACTConfig, ACTError

# Wider and deeper than the ACT baseline's "reduced" preset (width 128, 2 encoder layers), so the base
# is the big model and ULAP (~1.9 M trainable parameters) the small one; sized so that training fits
# ten minutes per chain on two cores (README "Learned base policies").
BASE_SIZES = {
    "base": {"dim_model": 256, "n_heads": 8, "dim_feedforward": 1024, "n_encoder_layers": 4,
             "n_decoder_layers": 1, "n_vae_encoder_layers": 1},
    "tiny": {"dim_model": 32, "n_heads": 2, "dim_feedforward": 64, "n_encoder_layers": 1,
             "n_decoder_layers": 1, "n_vae_encoder_layers": 1},      # tests and smoke only
}
# base.architecture -> base.size -> network settings. "mlp": ulap/learned/model.py ChunkMLPConfig fields;
# "act": BASE_SIZES above (ACT's fields).
ARCHITECTURES = {
    "mlp": {"base": {"reduce": 32, "hidden": 1024, "layers": 3},
            "tiny": {"reduce": 4, "hidden": 32, "layers": 1, "proprio_width": 8, "task_width": 4}},
    "act": BASE_SIZES,
}
MIN_CHUNK = 48          # the paper's longer-chunk comparison executes up to 48 of one chunk (App. F)


class BaseError(ValueError):
    """Bad learned-base configuration, checkpoint or observation (one line)."""


@dataclass(frozen=True)
class BaseTrainSettings:
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    kl_weight: float = 10.0
    seed: int = 0
    threads: int = 2
    max_train_examples: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def base_config(size: str, *, chunk: int, action_dim: int, proprio_dim: int, num_views: int, feature_dim: int,
                grid: int, num_tasks: int, kl_weight: float = 10.0) -> ACTConfig:
    """The ACT-style config of a size preset, shaped to the data."""
    if size not in BASE_SIZES:
        raise BaseError(f"base.size: expected one of {sorted(BASE_SIZES)}, got {size!r}")
    if chunk < MIN_CHUNK and size != "tiny":
        raise BaseError(f"base.chunk: expected >= {MIN_CHUNK} actions per call (paper App. F), got {chunk}")
    try:
        return ACTConfig(chunk=chunk, action_dim=action_dim, proprio_dim=proprio_dim, num_views=num_views,
                         feature_dim=feature_dim, grid=grid, num_tasks=num_tasks, kl_weight=kl_weight,
                         **BASE_SIZES[size])
    except ACTError as e:
        raise BaseError(str(e)) from None


def act_baseline_width() -> int:
    """Width of the ACT baseline's CPU preset, which an "act" base must exceed."""
    return int(REDUCED_SIZE["dim_model"])
