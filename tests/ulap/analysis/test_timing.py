"""The evaluation time breakdown: parts add up to the episode wall time, per family and overall."""
import pytest

from ulap.analysis.timing import PARTS, time_breakdown


def test_parts_add_up_to_the_total():
    rows = [{"family": "single", "total_ms": 100.0, "sim_ms": 40.0, "render_ms": 30.0, "decide_ms": 20.0,
             "vla_ms_total": 5.0, "local_ms_total": 12.0},
            {"family": "vla_only", "total_ms": 50.0, "sim_ms": 30.0, "render_ms": 0.0, "decide_ms": 10.0,
             "vla_ms_total": 9.0, "local_ms_total": 0.0}]
    out = {r["family"]: r for r in time_breakdown(rows)}
    assert list(out) == ["single", "vla_only", "ALL"]
    for r in out.values():
        assert sum(r[f"{k}_ms"] for k in PARTS) == pytest.approx(r["total_ms"])
        assert sum(r[f"{k}_share"] for k in PARTS) == pytest.approx(1.0)
    assert out["single"]["other_ms"] == pytest.approx(100 - 40 - 30 - 5 - 12)
    assert out["ALL"]["episodes"] == 2 and out["ALL"]["ms_per_episode"] == pytest.approx(75.0)
