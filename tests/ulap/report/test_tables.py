"""Every report table id is registered (ulap/report/tables.py) and named in the README's table map."""
import re
from pathlib import Path

import pytest

from ulap.report.tables import TABLES, table

ROOT = Path(__file__).resolve().parents[3]


def readme_map() -> str:
    text = (ROOT / "README.md").read_text()
    start = text.index("Where each report table comes from")
    return text[start:text.index("The sections themselves:", start)]


def test_every_registered_table_is_in_the_readme_map_and_nothing_else_is():
    named = set(re.findall(r"`([a-z_]+)`", readme_map()))
    assert sorted(set(TABLES) - named) == []
    assert sorted(named - set(TABLES)) == []


def test_every_literal_table_id_in_the_code_is_registered():
    used = {m for p in (ROOT / "ulap").rglob("*.py") for m in re.findall(r'\btable\(\s*"([a-z_]+)"', p.read_text())}
    used |= set(re.findall(r'"(variants_[a-z]+)"', (ROOT / "ulap/report/variants.py").read_text()))
    assert used and sorted(used - set(TABLES)) == []


def test_an_unregistered_id_is_refused():
    with pytest.raises(ValueError, match="'colours' is not in ulap/report/tables.py TABLES"):
        table("colours", "c", [], [("x", "text")], [])
