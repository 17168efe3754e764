"""[act]: the ACT baseline the `act` stage trains (stages/act.py)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from stages.config.section import Section


class Act(Section):
    """The ACT baseline (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison"; ulap/baselines/act): trained
    by the `act` stage on the encode stage's frozen features with ULAP's split (train.split_seed), used by
    evaluate's `act_rho<r>` baselines. Disabled: the stage writes an empty artifact."""
    enabled: bool = False
    size: Literal["reduced", "paper"] = "reduced"       # paper: width 512, LeRobot's layer counts (51.6M with ResNet18)
    epochs: int = Field(120, ge=1)                      # paper: ULAP's 120-epoch budget
    batch_size: int = Field(8, ge=1)                    # LeRobot's default
    lr: float = Field(1e-5, gt=0)                       # LeRobot's ACT preset (AdamW)
    weight_decay: float = Field(1e-4, ge=0)
    kl_weight: float = Field(10.0, ge=0)                # paper / LeRobot: beta = 10
    seed: int = 0
    threads: int = Field(2, ge=1)
    max_train_examples: int = Field(0, ge=0)            # 0 = all; a seeded subset caps CPU time
