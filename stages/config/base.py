"""[base]: the learned base policy the `base` stage trains (stages/base.py)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from stages.config.section import Section


class Base(Section):
    """The learned base policy of a chain (ulap/learned; the `base` stage), used when collect.policy =
    "learned": a visuomotor chunk policy behaviour-cloned on `demos` scripted-teacher rollouts per task
    (train-side initial states of set `demo_set`, audited against the eval states like the collect ones),
    generating `chunk` actions per call from the two views, proprioception and the task only (README
    "Learned base policies")."""
    demos: int = Field(60, ge=1)                        # teacher demonstrations per task
    demo_set: str = Field("demo", pattern=r"^[A-Za-z0-9_.-]+$")
    architecture: Literal["mlp", "act"] = "mlp"         # ulap/learned/model.py (why: its docstring); act: ACT-style CVAE
    # the base's own frozen vision encoder (a VLA's vision tower is not ULAP's: ULAP's encoder ablations
    # leave the base alone); the embedded default is ULAP's default encoder
    encoder: Literal["efficientnet-lite0", "efficientnet-lite2"] = "efficientnet-lite0"
    grid: Literal[1, 7, 14] = 7
    backend: Literal["torch", "onnx"] = "onnx"
    size: Literal["base", "tiny"] = "base"             # ulap/learned/config.py ARCHITECTURES; tiny: tests and smoke
    chunk: int = Field(48, ge=1, le=128)                # actions per call (paper App. F: up to 48 executed)
    stride: int = Field(4, ge=1)                        # recorded frames / examples every `stride` control steps
    epochs: int = Field(30, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    kl_weight: float = Field(10.0, ge=0)                # ACT's beta
    seed: int = 0
    threads: int = Field(2, ge=1)
    max_train_examples: int = Field(0, ge=0)            # 0 = all; a seeded subset caps CPU time
