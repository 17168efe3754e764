"""[audit]: the `audit` stage's disjointness tolerance (stages/audit.py)."""
from __future__ import annotations

from pydantic import Field

from stages.config.section import Section


class Audit(Section):
    tolerance: float = Field(1e-4, gt=0)                # paper App. B (VLA-JEPA): L-inf 1e-4
