"""The figures job draws in a temporary folder and hands back the same bytes the builders write."""
from pathlib import Path

import pytest

from ulap.jobs.figures import figure, figures_job
from ulap.report.figures import build_frontier, build_replay

SUMMARY = [{"condition": "vla_only", "family": "vla_only", "rho": "", "members": "", "task": "ALL",   # SYNTHETIC
            "success_rate": "0.9", "call_reduction": "0.0"},
           {"condition": "single_rho0.5", "family": "single", "rho": "0.5", "members": "1", "task": "ALL",
            "success_rate": "0.85", "call_reduction": "0.45"}]
REPLAY = [{"signal": "oracle", "fraction": "0.5", "rmse_reduction_pct": "12.5"}]                    # SYNTHETIC


def test_the_job_returns_the_builders_files_byte_for_byte(tmp_path):
    made = figures_job([figure("frontier", "frontier", SUMMARY, name="frontier"),
                        figure("replay", "replay", REPLAY)])
    direct = build_frontier(SUMMARY, tmp_path, name="frontier") + build_replay(REPLAY, tmp_path)
    assert sorted(made) == ["frontier", "replay"]
    files = {name: data for per in made.values() for name, data in per.items()}
    assert files == {Path(p).name: Path(p).read_bytes() for p in direct}
    assert sorted(made["replay"]) == ["replay.png", "replay.svg", "replay.vl.json"]


def test_an_unknown_builder_is_a_one_line_error():
    with pytest.raises(ValueError, match="figure 'f': unknown builder 'pie'; expected one of"):
        figure("f", "pie", [])
