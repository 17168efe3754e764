"""`ulap view`: MCAP episode -> rerun .rrd with cameras, proprio/action series and the branch marker."""
import pytest
from test_episodes import FakeEnv, Script

from ulap.cli.view import cli_main
from ulap.control.rollout import run_episode
from ulap.io.episodes import episode_bytes
from ulap.io.rerun import mcap_to_rrd


@pytest.fixture
def episode(tmp_path):
    r = run_episode(FakeEnv(size=16), Script("VL"), max_steps=12, exec_horizon=4, record_stride=4)
    d = r.to_dict()
    d["metadata"] = {"task": "fake", "seed": 1}
    return write_episode(tmp_path / "ep.mcap", d)


def write_episode(path, episode, **kwargs):
    path.write_bytes(episode_bytes(episode, **kwargs))
    return path


def test_rrd_written_and_loads_back(episode, tmp_path):
    import rerun as rr
    out = mcap_to_rrd(episode, tmp_path / "ep.rrd")
    assert out.stat().st_size > 1000
    reader = rr.chunk.RrdReader(out)
    assert len(reader.recordings()) == 1
    paths, rows = set(), {}
    for chunk in reader.stream():
        paths.add(chunk.entity_path)
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert {"/camera/agentview", "/camera/eye_in_hand", "/proprio", "/action", "/policy/branch"} <= paths
    assert rows["/policy/branch"] == 12 and rows["/camera/agentview"] == 3  # frames at steps 0, 4, 8
    again = mcap_to_rrd(episode, tmp_path / "again.rrd")
    assert again.stat().st_size > 1000


def test_cli(episode, tmp_path, capsys):
    assert cli_main([str(episode), "--out", str(tmp_path / "x.rrd")]) == 0
    assert (tmp_path / "x.rrd").stat().st_size > 0
    assert cli_main([str(episode)]) == 0 and episode.with_suffix(".rrd").exists()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap")
    assert cli_main([str(bad)]) == 2
    assert "bad.mcap" in capsys.readouterr().err
