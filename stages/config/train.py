"""[train]: the ULAP ensemble the `train` stage fits (stages/train.py)."""
from __future__ import annotations

from pydantic import Field, model_validator

from stages.config.section import Section


class TrainModel(Section):
    """Predictor ablations (paper App. "Ablation studies", input ablations); the token grid is encode.grid."""
    state_mlp: bool = True                              # False: no state MLP branch (trunk summary only)
    history: bool = True                                # False: no executed-action history in either branch


class Train(Section):
    model: TrainModel = TrainModel()
    members: int = Field(2, ge=1, le=8)                 # paper: 2 (4 for CALVIN)
    epochs: int = Field(120, ge=1)                      # paper: 120
    warmup_epochs: int = Field(8, ge=0)                 # paper: 8
    batch_size: int = Field(96, ge=1)
    # None: each batch's forward and backward in one pass (paper App. B); N: gradients accumulated over
    # passes of at most N samples, the same loss up to float rounding with 1/(batch/N) of the activations
    micro_batch: int | None = Field(None, ge=1)
    # bf16 autocast in training on the CPU as the paper's on GPU (App. B): faster only where the CPU has
    # native bf16 (AVX-512 BF16 or AMX); the numbers then depend on the CPU's bf16 kernels
    cpu_bf16: bool = False
    lr: float = Field(6e-4, gt=0)
    weight_decay: float = Field(0.05, ge=0)
    seed: int = 0
    split_seed: int = 0
    threads: int = Field(2, ge=1)
    max_train_examples: int = Field(0, ge=0)            # 0 = all; caps CPU time in small profiles
    # predictor horizon: actions predicted = executed actions in its history; None = benchmark.chunk_length.
    # Paper App. "LIBERO-Safety x pi0.5": five from the five previously executed (VLA chunks of ten)
    horizon: int | None = Field(None, ge=1, le=64)

    @model_validator(mode="after")
    def _warmup(self):
        if self.warmup_epochs >= self.epochs:
            raise ValueError(f"train.warmup_epochs: expected < train.epochs ({self.epochs}), got {self.warmup_epochs}")
        return self
