"""[report]: the report's title (stages/report.py)."""
from __future__ import annotations

from stages.config.section import Section


class Report(Section):
    title: str = "VLA-ULAP on the embedded robosuite benchmark"
