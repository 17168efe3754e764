"""[costs]: cost profiles and the latency measurement (stages/costs.py)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline import DataPath
from stages.config.section import Section


class Costs(Section):
    table: DataPath = "ulap/analysis/device_costs.toml"   # device cost profiles (relative to the project)
    profiles: list[str] = Field(default_factory=lambda: ["paper_groot_a6000_jetson", "this_machine"])
    # prior-method comparison (paper the prior-methods comparison figure): local path -> profile pricing it (one shared VLA)
    comparison_profiles: dict[Literal["ulap", "act", "sp_vla", "rt_cache"], str] = Field(
        default_factory=lambda: {"ulap": "paper_jepa_a6000_ulap", "act": "paper_jepa_a6000_act",
                                 "sp_vla": "paper_jepa_a6000_spvla"})
    warmup_calls: int = Field(5, ge=0)
    blocks: int = Field(5, ge=1)
    calls_per_block: int = Field(10, ge=1)
