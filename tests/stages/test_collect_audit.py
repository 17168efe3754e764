"""collect + audit through the real CLI on a tiny manifest."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TINY = """
[experiment]
name = "tiny"
[benchmark]
tasks = ["lift"]
camera_size = 64
[initial_states]
eval_count = 2
{init}
[collect]
attempts = 3
min_success_rate = 0.6
[evaluate]
tasks = ["lift"]
"""

pytestmark = pytest.mark.slow


def run(tmp_path, *args, store="artifacts", check=True):
    env = dict(os.environ, ULAP_ARTIFACTS=str(tmp_path / store), ULAP_REPORTS=str(tmp_path / "reports"))
    proc = subprocess.run([sys.executable, "-m", "stages.cli", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(proc.stderr)
    return proc


def files(root: Path, stage: str) -> dict[str, bytes]:
    (d,) = [p for p in (root / stage).iterdir() if p.is_dir()]
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.format(init=""))
    return path


def test_collect_deterministic_across_workers_and_ray(tmp_path, tiny):
    run(tmp_path, "run", "audit", "--manifest", str(tiny), "--workers", "1", store="a1")
    one = files(tmp_path / "a1", "collect")
    assert any(k.endswith(".mcap") for k in one) and "episodes.csv" in one
    run(tmp_path, "run", "collect", "--manifest", str(tiny), "--workers", "2", store="a2")
    assert files(tmp_path / "a2", "collect") == one
    run(tmp_path, "run", "collect", "--manifest", str(tiny), "--executor", "ray", "--workers", "2", store="a3")
    assert files(tmp_path / "a3", "collect") == one
    # a truncated episode file is reported by verify, naming it
    mcap = next((tmp_path / "a1" / "collect").glob("*/episodes/lift/0000.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-100])
    proc = run(tmp_path, "verify", store="a1", check=False)
    assert proc.returncode == 1 and "0000.mcap" in proc.stderr


def test_audit_fails_when_sets_overlap(tmp_path):
    path = tmp_path / "overlap.toml"
    path.write_text(TINY.format(init='eval_set = "train"\neval_seed = 1000'))
    proc = run(tmp_path, "run", "encode", "--manifest", str(path), "--workers", "1", check=False)
    assert proc.returncode == 3, proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    assert "train/eval initial states disjoint" in line and "lift/train/0000" in line and "distance 0" in line
    assert not (tmp_path / "artifacts" / "audit").exists() or not any((tmp_path / "artifacts" / "audit").glob("*/manifest.json"))
    assert not (tmp_path / "artifacts" / "encode").exists()


METAWORLD = """
[experiment]
name = "tiny_metaworld"
[benchmark]
name = "metaworld"
tasks = ["reach-v3"]
camera_size = 64
[initial_states]
eval_count = 2
eval_set = "train"
eval_seed = 1000
[collect]
attempts = 2
min_success_rate = 0.5
[evaluate]
latency = false
"""


def test_overlapping_metaworld_initial_states_stop_the_dag_with_one_line(tmp_path):
    path = tmp_path / "overlap_mw.toml"
    path.write_text(METAWORLD)
    proc = run(tmp_path, "run", "train", "--manifest", str(path), "--workers", "1", check=False)
    assert proc.returncode == 3, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and "train/eval initial states disjoint" in errors[0]
    assert "reach-v3/train/0000" in errors[0] and "distance 0" in errors[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "artifacts" / "encode").exists()     # encode runs after the audit, never before
