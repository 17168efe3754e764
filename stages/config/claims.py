"""[claims]: the ledger of the paper's printed numbers (stages/claims.py)."""
from __future__ import annotations

from pipeline import DataPath
from stages.config.section import Section


class Claims(Section):
    ledger: DataPath = "ulap/report/claims_ledger.toml"    # the paper's printed numbers and their primitives
