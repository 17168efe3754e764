"""[evaluate]: the closed-loop grids of the `evaluate` stage (stages/evaluate.py)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from stages.config.section import Section, checked_fraction
from ulap.baselines.conditions import check_baseline


class Latency(Section):
    """Latency-aware execution (paper §4.5, App. "LIBERO-Safety x pi0.5"): VLA-only vs VLA-ULAP under a
    VLA delay of `delay_steps` control steps (local delay 0), the VLA's chunk length benchmark.chunk_length
    (paper: ten generated), `exec_horizon` executed by both paths; needs a predictor of that horizon
    (train.horizon), trained on rollouts with these chunks (manifests/latency.toml)."""
    task: str = "lift_moving"                           # a dynamic task (paper: LIBERO-Safety obstacle avoidance)
    delay_steps: int = Field(3, ge=0)                   # paper App.: "three injected delay steps for the VLA"
    exec_horizon: int = Field(5, ge=1)                  # paper App.: "both paths execute five per decision"
    rho: str = "0.5"                                    # paper App.: "a fixed 50% local schedule"
    episodes: int = Field(100, ge=1)                    # per condition (paper: 50 initial states x 4 = 200)

    @field_validator("rho")
    @classmethod
    def _rho(cls, v):
        return checked_fraction(v)


class Evaluate(Section):
    tasks: list[str] = Field(default_factory=list)       # empty: every benchmark task without an exec_horizon
                                                        # override ([] for manifests/latency.toml: the latency block only)
    fractions: list[str] = Field(default_factory=lambda: [f"{i / 10:.1f}" for i in range(2, 11)], min_length=1)
    families: list[Literal["single", "ensemble"]] = Field(default_factory=lambda: ["single", "ensemble"], min_length=1)
    risk_aware: bool = False
    risk_ensemble: bool = False                         # App. D credit scheduler on the K-member ensemble (beyond the paper)
    longer_chunks: list[int] = Field(default_factory=list)   # H' > H (paper App. F)
    baselines: list[str] = Field(default_factory=list)  # paper §4.2: sp_vla_{official,x8,x32}, rt_cache_L{4..16}
    recordings_per_condition: int = Field(1, ge=0)      # MCAP (+ `ulap view` -> rerun) per condition
    backend: Literal["torch", "onnx"] = "onnx"          # local path (ulap/predictor/local_path.py); match encode.backend
    threads: int = Field(1, ge=1)                       # torch/ORT threads per worker (fixed: results
                                                        # must not depend on the worker count)
    latency: Latency | None = None                      # [evaluate.latency]: its own predictor, manifests/latency.toml
    # false: evaluate on undisturbed scenes although benchmark.disturbances shaped the training rollouts
    # (the longer-chunk comparison with and without disturbances, paper App. F)
    disturbances: bool = True

    @field_validator("latency", mode="before")
    @classmethod
    def _latency_off(cls, v):
        return None if v is False else v                # `latency = false`: no latency-aware runs

    @field_validator("fractions")
    @classmethod
    def _fractions(cls, v):
        return [checked_fraction(f) for f in v]

    @field_validator("baselines")
    @classmethod
    def _baselines(cls, v):
        if len(set(v)) != len(v):
            raise ValueError(f"evaluate.baselines: duplicate entries in {v}")
        return [check_baseline(b) for b in v]
