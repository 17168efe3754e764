"""Idle-subtracted energy per call, e = (E_active - P_idle T) / N (paper App. B), and `ulap energy`."""
from __future__ import annotations

import json

import pytest

from ulap.analysis.energy import (
    TraceError,
    energy_per_call,
    idle_power,
    integrate,
    read_trace,
)
from ulap.cli.energy import cli_main


def _trace(path, rows, header="time,watts"):
    path.write_text(header + "\n" + "".join(f"{t},{w}\n" for t, w in rows))
    return path


def test_trapezoid_and_idle_subtraction():
    assert integrate([0.0, 1.0, 3.0], [10.0, 20.0, 20.0]) == pytest.approx(15.0 + 40.0)
    res = energy_per_call([0.0, 2.0], [10.0, 10.0], calls=4, idle_watts=5.0)
    assert res["energy_per_call_j"] == pytest.approx((20.0 - 10.0) / 4)
    assert res["duration_s"] == 2.0 and res["mean_active_watts"] == pytest.approx(10.0)


def test_jetson_scale_example():
    """Table tab:jetson-single-ensemble powers (11.12 W active, 5.68 W idle) over a 1 s window of 45 calls."""
    res = energy_per_call([0.0, 0.5, 1.0], [11.12, 11.12, 11.12], calls=45, idle_watts=5.68)
    assert res["energy_per_call_j"] == pytest.approx((11.12 - 5.68) / 45)


def test_idle_power_pools_before_and_after_windows():
    before = ([0.0, 1.0], [5.0, 5.0])
    after = ([10.0, 13.0], [6.0, 6.0])
    assert idle_power([before, after]) == pytest.approx((5.0 + 18.0) / 4.0)


def test_cli_with_idle_watts_and_idle_traces(tmp_path, capsys):
    active = _trace(tmp_path / "active.csv", [(0, 10), (1, 12), (2, 10)])
    assert cli_main([str(active), "--calls", "11", "--idle-watts", "4", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["energy_per_call_j"] == pytest.approx((22.0 - 8.0) / 11)
    idle1 = _trace(tmp_path / "idle1.csv", [(0, 4), (1, 4)])
    idle2 = _trace(tmp_path / "idle2.csv", [(5, 4), (6, 4)])
    assert cli_main([str(active), "--calls", "11", "--idle-trace", str(idle1), "--idle-trace", str(idle2)]) == 0
    assert capsys.readouterr().out.startswith("1.27273 J per call")


@pytest.mark.parametrize("rows, header, args, what", [
    ([(0, 10), (2, 10), (1, 10)], "time,watts", [], "row 3: time 1.0 is not after"),
    ([(0, 10), (0, 10)], "time,watts", [], "row 2"),
    ([(0, 10), (1, 10)], "t,watts", [], "missing column 'time'"),
    ([(0, 10), (1, 10)], "time,power", [], "missing column 'watts'"),
    ([(0, "x"), (1, 10)], "time,watts", [], "row 1"),
    ([(0, 10)], "time,watts", [], "at least 2 samples"),
    ([(0, 10), (1, 10)], "time,watts", ["--calls", "0", "--idle-watts", "1"], "expected an integer >= 1"),
    ([(0, 10), (1, 10)], "time,watts", ["--calls", "2", "--idle-watts", "-1"], "idle power"),
    ([(0, 10), (1, 10)], "time,watts", ["--calls", "2"], "one of the arguments"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, rows, header, args, what):
    path = _trace(tmp_path / "trace.csv", rows, header)
    argv = [str(path)] + (args or ["--calls", "3", "--idle-watts", "1"])
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert what in err and "\n" not in err, err
    if "row" in what or "column" in what:
        assert str(path) in err


def test_read_trace_errors_name_the_file(tmp_path):
    with pytest.raises(TraceError, match="cannot read"):
        read_trace(tmp_path / "absent.csv")
    with pytest.raises(TraceError, match="calls"):
        energy_per_call([0.0, 1.0], [1.0, 1.0], calls=0, idle_watts=0.0)
