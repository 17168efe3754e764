"""[plan]: the fleet planner's example fleet (stages/plan.py)."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from stages.config.section import Section


class Plan(Section):
    """An example fleet for the planner (beyond the paper; §1 only illustrates the question)."""
    robots: dict[str, Annotated[int, Field(ge=0)]] = Field(default_factory=dict)   # task -> robots; empty = skip planning
    capacity: float = Field(10.0, gt=0)                    # server VLA calls per second
    decision_rate: float = Field(1.25, gt=0)               # decisions/s per robot: 20 Hz control / H = 16
    retention: float = Field(0.95, gt=0, le=1)
    families: list[Literal["single", "ensemble"]] = Field(default_factory=lambda: ["single", "ensemble"])
