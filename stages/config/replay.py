"""[replay]: the offline scheduler comparison (stages/replay.py)."""
from __future__ import annotations

from pydantic import Field, field_validator

from stages.config.section import Section, checked_fraction


class Replay(Section):
    fractions: list[str] = Field(default_factory=lambda: [f"{i / 10:.1f}" for i in range(2, 10)], min_length=1)
    oracle: bool = True                                  # exact MILP bound (cvxpy + HiGHS)

    @field_validator("fractions")
    @classmethod
    def _fractions(cls, v):
        return [checked_fraction(f) for f in v]
