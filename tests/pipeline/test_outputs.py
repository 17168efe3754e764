"""Declared outputs: the engine refuses a file a stage wrote but did not declare and a declared output it
did not write (one line each, nothing published); `ctx.output` refuses an undeclared name up front."""
import pytest
from pydantic import BaseModel

from pipeline import App, Stage
from pipeline.engine import Engine
from pipeline.errors import PipelineError
from pipeline.manifest import load_manifest

WRITES: dict = {}


def run_writer(ctx):
    for rel in WRITES["files"]:
        path = ctx.output(rel) if WRITES.get("via_output") else ctx.out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(rel)


class Schema(BaseModel):
    pass


def build(tmp_path, files, outputs=("table.csv", "episodes/*.mcap"), optional=("notes.txt",), via_output=False):
    WRITES.clear()
    WRITES.update(files=files, via_output=via_output)
    stages = [Stage("writer", run_writer, outputs=outputs, optional_outputs=optional)]
    app = App(name="t", root=tmp_path, stages=stages, schema=Schema, packages=(), store_dir=tmp_path / "store")
    (tmp_path / "manifests").mkdir(exist_ok=True)
    path = tmp_path / "manifests" / "m.toml"
    path.write_text("")
    return Engine(app, load_manifest(str(path), tmp_path / "manifests", Schema, groups=app.instance_groups))


def published(tmp_path) -> list:
    return sorted(p.name for p in (tmp_path / "store").glob("writer/*/manifest.json"))


def test_declared_files_publish(tmp_path):
    build(tmp_path, ["table.csv", "episodes/a.mcap", "episodes/b.mcap"], via_output=True).run()
    assert published(tmp_path) == ["manifest.json"]


@pytest.mark.parametrize("files, message", [
    (["table.csv", "episodes/a.mcap", "extra.json"], "stage 'writer' wrote 'extra.json', which it does not declare"),
    (["table.csv"], "stage 'writer' did not write its declared output 'episodes/*.mcap'"),
])
def test_an_undeclared_or_missing_output_is_one_line_and_nothing_is_published(tmp_path, files, message):
    with pytest.raises(PipelineError) as info:
        build(tmp_path, files).run()
    assert message in str(info.value) and "\n" not in str(info.value)
    assert published(tmp_path) == [] and not any((tmp_path / "store" / ".tmp").glob("*"))


def test_ctx_output_refuses_an_undeclared_name_before_writing(tmp_path):
    with pytest.raises(PipelineError, match="output 'other.csv' is not declared"):
        build(tmp_path, ["other.csv"], via_output=True).run()
