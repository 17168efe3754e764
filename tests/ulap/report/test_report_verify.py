"""Report verification finds tables by id (a renamed caption cannot drop a table from the check), and
every printed success rate, retention and call reduction is recomputed from the episode rows."""
from __future__ import annotations

from ulap.report.render import parse_markdown_tables, render_report
from ulap.report.sections import FRONTIER, table
from ulap.report.verify import recompute, verify


def episode(cond, family, success, vla_calls, task="lift"):
    return {"task": task, "condition": cond, "family": family, "success": success, "vla_calls": vla_calls,
            "delay_steps": 0}


EPISODES = [episode("vla_only", "vla_only", 1, 4), episode("vla_only", "vla_only", 1, 4),
            episode("single_rho0.5", "single", 1, 2), episode("single_rho0.5", "single", 0, 2)]


def rows_for(truth, caption_cond=None):
    out = []
    for (cond, task), v in sorted(truth.items()):
        out.append({"condition": cond, "task": task, "episodes": 2, "successes": 0, **v})
    return out


def report(tmp_path, caption: str, rows) -> str:
    sections = [{"title": "Frontier", "tables": [table("frontier", caption, rows, FRONTIER, ["0123456789abcdef"])]}]
    render_report("t", sections, tmp_path)
    return (tmp_path / "report.md").read_text()


def test_tables_are_found_by_id_whatever_their_caption(tmp_path):
    md = report(tmp_path, "Anything at all", rows_for(recompute(EPISODES)))
    assert [t["id"] for t in parse_markdown_tables(md)] == ["frontier"]
    assert verify(md, EPISODES) == []


def test_a_wrong_printed_number_is_caught(tmp_path):
    truth = recompute(EPISODES)
    truth[("single_rho0.5", "ALL")]["call_reduction"] = 0.4     # true value 0.5
    problems = verify(report(tmp_path, "Frontier per condition", rows_for(truth)), EPISODES)
    assert any("single_rho0.5/ALL call_reduction printed 40.0%" in p for p in problems), problems


def test_a_report_without_the_frontier_table_fails(tmp_path):
    sections = [{"title": "Other", "tables": [table("costs", "Costs", [{"condition": "x"}], [("condition", "text")], [])]}]
    render_report("t", sections, tmp_path)
    problems = verify((tmp_path / "report.md").read_text(), EPISODES)
    assert any("no table with id 'frontier'" in p for p in problems)
