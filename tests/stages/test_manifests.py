"""The real manifest schema: every shipped manifest validates; bad input is one line naming file and key."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
GOOD = """
[experiment]
name = "t"
[benchmark]
tasks = ["lift", "lift_moving"]
[collect]
attempts = 2
[evaluate]
tasks = ["lift"]
"""


def ulap(*args, tmp_path):
    env = dict(os.environ, ULAP_ARTIFACTS=str(tmp_path / "artifacts"), ULAP_REPORTS=str(tmp_path / "reports"))
    return subprocess.run([sys.executable, "-m", "stages.cli", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("name", sorted(p.stem for p in (REPO / "manifests").glob("*.toml") if p.stem != "costs"))
def test_shipped_manifests_validate(name, tmp_path):
    proc = ulap("status", "--manifest", name, tmp_path=tmp_path)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("edit,needles", [
    (("\"lift\", \"lift_moving\"]", "\"lfit\", \"lift_moving\"]"), ["benchmark.tasks", "lfit", "lift"]),
    (("[benchmark]", "[benchmark]\ncamera_size = 8"), ["benchmark.camera_size", "greater than or equal to 32"]),
    (("[benchmark]", "[benchmark]\nstride = 0"), ["benchmark.stride", "greater than or equal to 1"]),
    (("attempts = 2", "attempts = 0"), ["collect.attempts", "greater than or equal to 1"]),
    (("[benchmark]", "[initial_states]\neval_set = \"\"\n[benchmark]"), ["initial_states.eval_set"]),
    (("[evaluate]", "[evaluate]\nfractions = [\"1.5\"]"), ["evaluate.fractions", "(0, 1]"]),
    (("[evaluate]", "[evaluate]\nfractions = []"), ["evaluate.fractions", "at least 1"]),
    (("[evaluate]", "[evaluate]\nlonger_chunks = [8]"), ["evaluate.longer_chunks", "H' > benchmark.chunk_length"]),
    (("[evaluate]", "[evaluate]\nlatency = { delay_steps = -1 }"), ["evaluate.latency.delay_steps", "greater than or equal to 0"]),
    (("[evaluate]", "[evaluate]\nfamiles = [\"single\"]"), ["evaluate.familes", "did you mean 'evaluate.families'"]),
    (("[train]" if False else "[collect]", "[train]\nepochs = 2\nwarmup_epochs = 4\n[collect]"), ["train.warmup_epochs"]),
    # every number finite, and counts in range, before the first stage (status already refuses)
    (("[collect]", "[train]\nlr = inf\n[collect]"), ["train.lr", "finite number"]),
    (("[collect]", "[plan]\ncapacity = inf\nrobots = { lift = 1 }\n[collect]"), ["plan.capacity", "finite number"]),
    (("[collect]", "[audit]\ntolerance = nan\n[collect]"), ["audit.tolerance", "finite number"]),
    (("[benchmark]", "[benchmark]\ndisturbances = { pushes = 1, push_distance = inf }"),
     ["benchmark.disturbances.push_distance", "finite number"]),
    (("[collect]", "[plan]\nrobots = { lift = -4 }\n[collect]"), ["plan.robots.lift", "greater than or equal to 0"]),
    (("[collect]", "[base]\nlr = nan\n[collect]"), ["base.lr", "finite number"]),
    (("attempts = 2", "attempts = 2\npolicy = \"learned\"\n[base]\nchunk = 8"), ["base.chunk", "expected base.chunk >= 16"]),
])
def test_bad_manifest_one_line(edit, needles, tmp_path):
    text = GOOD.replace(*edit)
    assert text != GOOD
    path = tmp_path / "bad.toml"
    path.write_text(text)
    proc = ulap("status", "--manifest", str(path), tmp_path=tmp_path)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert str(path) in lines[0]
    for n in needles:
        assert n in lines[0], lines[0]


def test_unknown_policy_is_one_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace("attempts = 2", "attempts = 1\npolicy = \"teachr\""))
    proc = ulap("run", "collect", "--manifest", str(path), "--workers", "1", tmp_path=tmp_path)
    assert proc.returncode == 2 and "did you mean 'teacher'" in proc.stderr, proc.stderr


# ---- extends: variants state only what differs -------------------------------------------------
def _write(d: Path, name: str, text: str) -> Path:
    p = d / f"{name}.toml"
    p.write_text(text)
    return p


def _load(d: Path, name: str):
    from pipeline.manifest import load_manifest
    from stages.config import ManifestSchema

    return load_manifest(name, d, ManifestSchema, groups=("benchmarks", "variants"))


def test_extends_merges_tables_key_by_key_then_validates(tmp_path):
    _write(tmp_path, "base", GOOD)
    _write(tmp_path, "child", 'extends = "base"\n[experiment]\nname = "child"\n[collect]\nmin_success_rate = 0.5\n'
                              '[train]\nmodel = { state_mlp = false }\n')
    m = _load(tmp_path, "child").data
    assert m["experiment"]["name"] == "child" and m["collect"]["attempts"] == 2 and m["collect"]["min_success_rate"] == 0.5
    assert m["train"]["model"]["state_mlp"] is False and m["train"]["model"]["history"] is True
    assert m["evaluate"]["tasks"] == ["lift"]


def test_extends_chain_and_cycle(tmp_path):
    from pipeline.errors import PipelineError

    _write(tmp_path, "base", GOOD)
    _write(tmp_path, "mid", 'extends = "base"\n[collect]\nattempts = 3\n')
    _write(tmp_path, "leaf", 'extends = "mid"\n[train]\nepochs = 4\nwarmup_epochs = 1\n')
    m = _load(tmp_path, "leaf").data
    assert (m["collect"]["attempts"], m["train"]["epochs"]) == (3, 4)
    _write(tmp_path, "a", 'extends = "b"\n')
    _write(tmp_path, "b", 'extends = "a"\n')
    with pytest.raises(PipelineError, match="extends: cycle a.toml -> b.toml -> a.toml"):
        _load(tmp_path, "a")


def test_extends_errors_name_the_child_file(tmp_path):
    from pipeline.errors import PipelineError

    _write(tmp_path, "base", GOOD)
    _write(tmp_path, "typo", 'extends = "bsae"\n')
    with pytest.raises(PipelineError, match=r"typo.toml: extends: .*did you mean 'base'"):
        _load(tmp_path, "typo")
    _write(tmp_path, "bad", 'extends = "base"\n[collect]\nattempts = 0\n')
    with pytest.raises(PipelineError, match=r"bad.toml: collect.attempts: .*greater than or equal to 1"):
        _load(tmp_path, "bad")


def test_generated_manifests_match_their_generator_and_carry_no_machine_paths():
    sys.path.insert(0, str(REPO / "manifests"))
    try:
        import generate
    finally:
        sys.path.pop(0)
    for name, manifest in generate.profiles().items():
        text = (REPO / "manifests" / f"{name}.toml").read_text()
        assert text == generate.render(manifest), f"manifests/{name}.toml is stale: run python manifests/generate.py"
        assert "/home/" not in text and "/work/" not in text and "/root/" not in text
        assert _load(REPO / "manifests", name).data["experiment"]["name"] == name
