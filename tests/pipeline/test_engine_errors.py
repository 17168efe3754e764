"""Bad input gets one line and a non-zero exit; damaged artifacts are reported, never read."""
import shutil

import pytest

BASE = "[numbers]\ncount = 20\nseed = 1\n"


def one_line_error(proc, *needles):
    assert proc.returncode != 0, proc.stderr
    lines = [l for l in proc.stderr.strip().splitlines() if not l.startswith("[")]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize("text,needles", [
    (BASE + "[squares]\npowr = 2\n", ["squares.powr", "did you mean 'squares.power'"]),
    (BASE.replace("count = 20", "count = 'x'"), ["numbers.count", "integer"]),
    (BASE.replace("count = 20", "count = 0"), ["numbers.count", "greater than or equal to 1"]),
    ("[numbers]\nseed = 1\n", ["numbers.count", "required"]),
    (BASE + "[squares\npower=2\n", ["malformed TOML"]),
    (BASE + "[extra]\nx = 1\n", ["extra", "unknown key"]),
])
def test_bad_manifests(demo, text, needles):
    demo.manifest(text)
    line = one_line_error(demo.cli("run", check=False), *needles)
    assert "base.toml" in line


def test_missing_manifest(demo):
    one_line_error(demo.cli("run", "--manifest", "bsae", check=False), "no manifest named 'bsae'", "did you mean 'base'")


def test_unknown_stage(demo):
    one_line_error(demo.cli("run", "sqares", check=False), "unknown stage 'sqares'", "did you mean 'squares'")


def test_unknown_command(demo):
    one_line_error(demo.cli("rnu", check=False), "unknown command", "did you mean 'run'")


def test_tampered_manifest_json(demo):
    demo.cli("run")
    m = next((demo.root / "artifacts" / "squares").glob("*/manifest.json"))
    m.write_text(m.read_text().replace('"squares.power": 2', '"squares.power": 9'))
    status = demo.cli("status").stdout
    assert "squares  invalid" in status and "manifest.json" in status and "tampered" in status
    assert "total" in status  # the whole table, not one error
    assert demo.cli("verify", check=False).returncode == 1
    assert demo.ran(demo.cli("run")) == {"squares"}  # rebuilt; the damaged copy is kept in .trash
    assert len(list((demo.root / "artifacts" / ".trash").iterdir())) == 1
    assert demo.cli("verify").returncode == 0


def test_artifact_deleted_by_hand(demo):
    demo.cli("run")
    shutil.rmtree(next((demo.root / "artifacts" / "squares").glob("*/")))
    assert "stale" in demo.cli("status").stdout
    one_line_error(demo.cli("run", "total", "--only", check=False), "upstream 'squares'")
    assert demo.ran(demo.cli("run")) == {"squares"}  # rebuilt; total's key is unchanged


def test_output_file_deleted_by_hand(demo):
    demo.cli("run")
    next((demo.root / "artifacts" / "squares").glob("*/squares.json")).unlink()
    proc = demo.cli("verify", check=False)
    assert proc.returncode == 1 and "output 'squares.json' is missing" in proc.stderr
    status = demo.cli("status").stdout
    assert "squares  invalid" in status and "squares.json" in status and "missing" in status
    one_line_error(demo.cli("run", "total", "--only", check=False), "upstream 'squares' is invalid", "squares.json")
    assert demo.ran(demo.cli("run")) == {"squares"}
    assert demo.cli("verify").returncode == 0


def test_bad_workers_and_executor(demo):
    one_line_error(demo.cli("run", "--workers", "0", check=False), "--workers")
    one_line_error(demo.cli("run", "--executor", "slurm", check=False), "unknown executor 'slurm'")


def test_failing_check_publishes_nothing(demo):
    (demo.root / "demo" / "stage_total.py").write_text(
        "def run(ctx):\n    (ctx.out / 'total.txt').write_text('x')\n    ctx.check('total recomputed', 1, 2)\n")
    one_line_error(demo.cli("run", check=False), "check 'total recomputed' failed", "expected 1, found 2")
    assert not (demo.root / "artifacts" / "total").exists() or not any((demo.root / "artifacts" / "total").glob("*/manifest.json"))


def test_show_missing(demo):
    one_line_error(demo.cli("show", "total", check=False), "no artifact for stage 'total'")


def test_a_count_that_is_not_finite_json_is_a_one_line_error_naming_stage_and_count(tmp_path):
    import math

    import pytest

    from pipeline.errors import PipelineError
    from pipeline.stage import Context

    ctx = Context(stage="train:mw", out=tmp_path, params={}, manifest=None, inputs={}, mapper=None)
    ctx.count("ok", 1.5)
    with pytest.raises(PipelineError, match=r"stage 'train:mw': count 'rmse': nan is not a finite JSON value"):
        ctx.count("rmse", math.nan)
    assert ctx.counts == {"ok": 1.5}
