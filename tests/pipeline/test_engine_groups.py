"""Instance groups (`[suites.NAME]` beside `[variants.NAME]`, each gathered by its own stage),
order-only dependencies (Stage.after) and empty tables clearing inherited ones."""
import json

import pytest

from pipeline import App, Stage
from pipeline.manifest import deep_merge

BASE = "[numbers]\ncount = 20\nseed = 1\n\n[squares]\npower = 2\n"
GROUPS = BASE + ("\n[variants.cube]\nsquares = { power = 3 }\n"
                 "\n[suites.more]\nnumbers = { count = 30 }\n")
APP = "demo_groups_app.py"


def gathered(demo, stage):
    return json.loads(next((demo.root / "artifacts" / stage).glob("*/compare.json")).read_text())


def test_each_gathering_stage_reads_only_its_group(demo):
    demo.manifest(GROUPS)
    proc = demo.cli("run", script=APP)
    assert {"total:cube", "total:more", "compare", "overview"} <= demo.ran(proc)
    assert gathered(demo, "compare")["order"] == ["base", "cube"]
    assert gathered(demo, "overview")["order"] == ["base", "more"]
    assert gathered(demo, "overview")["overrides"] == {"more": {"numbers.count": 30}}
    # a change to the suite reruns the suite's chain and `overview`, never `compare`
    demo.manifest(GROUPS.replace("count = 30", "count = 31"))
    ran = demo.ran(demo.cli("run", script=APP))
    assert ran == {"numbers:more", "check:more", "squares:more", "total:more", "overview"}


def test_instance_names_are_unique_across_groups(demo):
    demo.manifest(GROUPS + "\n[suites.cube]\nnumbers = { count = 5 }\n")
    err = demo.cli("status", check=False, script=APP).stderr.strip()
    assert len(err.splitlines()) == 1 and "variants.cube: the name is already used by [suites.cube]" in err
    demo.manifest(BASE + "\n[suites.bad]\nnumbers = { count = 0 }\n")
    err = demo.cli("status", check=False, script=APP).stderr.strip()
    assert "suite 'bad': numbers.count: " in err


def test_an_order_only_dependency_runs_first_but_never_enters_the_key(demo):
    demo.manifest(BASE)
    proc = demo.cli("run", "squares", script=APP)
    assert demo.ran(proc) == {"numbers", "check", "squares"}
    assert proc.stderr.index("[check] ran") < proc.stderr.index("[squares] ran")
    parts = demo.meta("squares")["parts"]
    assert set(parts["inputs"]) == {"numbers"}
    # `check` reads total.label: changing it reruns check, and squares stays cached
    demo.manifest(BASE + '\n[total]\nlabel = "sum"\n')
    ran = demo.ran(demo.cli("run", "squares", script=APP))
    assert ran == {"check"}


def test_a_failing_order_only_dependency_stops_the_run_before_its_dependents(demo):
    demo.manifest(BASE + '\n[total]\nlabel = "reject"\n')
    proc = demo.cli("run", "squares", check=False, script=APP)
    assert proc.returncode != 0 and "check 'label accepted' failed" in proc.stderr
    assert "[squares] ran" not in proc.stderr and "[numbers] ran" in proc.stderr


def test_stage_declarations_reject_a_dependency_that_is_also_order_only():
    with pytest.raises(ValueError, match="both a dependency and an order-only"):
        Stage("b", "m:f", deps=("a",), after=("a",))
    with pytest.raises(ValueError, match="gather_groups needs deps_all_variants"):
        Stage("b", "m:f", gather_groups=("suites",))


def test_after_orders_instances_of_the_same_variant():
    from pydantic import BaseModel

    stages = [Stage("a", "m:f"), Stage("gate", "m:f"), Stage("b", "m:f", deps=("a",), after=("gate",))]
    app = App(name="t", root=".", stages=stages, schema=BaseModel, packages=())
    insts = {i.name: i for i in app.instances({"v": "variants"})}
    assert insts["b:v"].after == ("gate:v",) and insts["b:v"].inputs == (("a", "a:v"),)
    order = [i.name for i in app.instances({"v": "variants"})]
    assert order.index("gate:v") < order.index("b:v")


def test_an_empty_table_clears_the_inherited_one():
    base = {"benchmark": {"exec_horizon": {"lift_moving": 8}, "tasks": ["lift"]}}
    out = deep_merge(base, {"benchmark": {"exec_horizon": {}, "tasks": ["reach"]}})
    assert out == {"benchmark": {"exec_horizon": {}, "tasks": ["reach"]}}
    assert deep_merge(base, {"benchmark": {"exec_horizon": {"stack": 4}}})["benchmark"]["exec_horizon"] == \
        {"lift_moving": 8, "stack": 4}


def test_a_derived_manifest_drops_an_inherited_instance_with_false(demo):
    demo.manifest(GROUPS)
    demo.manifest('extends = "base"\nsuites.more = false\n\n[variants.cube]\nsquares = { power = 4 }\n', "small")
    out = demo.cli("status", "--manifest", "small", script=APP).stdout
    assert "total:cube" in out and ":more" not in out
    demo.manifest('extends = "base"\nsuites.more = 3\n', "bad")
    err = demo.cli("status", "--manifest", "bad", check=False, script=APP).stderr.strip()
    assert len(err.splitlines()) == 1 and "suites.more: expected a table of overrides (or false" in err
