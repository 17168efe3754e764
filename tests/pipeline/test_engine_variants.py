"""Variants as stage instances on the demonstration DAG: `[variants.NAME]` overrides, shared artifacts
by key, instance addressing in run/status/show, gathering stages (Stage.deps_all_variants)."""
import json

BASE = "[numbers]\ncount = 20\nseed = 1\n\n[squares]\npower = 2\n"
CUBE = BASE + "\n[variants.cube]\nsquares = { power = 3 }\n"
TWO = CUBE + "\n[variants.relabel]\n\"total.label\" = \"sum\"\n"


def artifact_dirs(demo, stage):
    return sorted(d.name for d in (demo.root / "artifacts" / stage).iterdir() if d.is_dir())


def test_variant_instances_run_and_share_artifacts_whose_key_is_unchanged(demo):
    demo.manifest(CUBE)
    proc = demo.cli("run")
    assert demo.ran(proc) == {"numbers", "squares", "total", "squares:cube", "total:cube"}
    assert "[numbers:cube] cached" in proc.stderr            # same key as numbers: one artifact
    assert len(artifact_dirs(demo, "numbers")) == 1
    assert len(artifact_dirs(demo, "squares")) == 2 and len(artifact_dirs(demo, "total")) == 2
    squares = {d: json.loads((demo.root / "artifacts" / "squares" / d / "squares.json").read_text())
               for d in artifact_dirs(demo, "squares")}
    values = sorted(sorted(v.values())[-1] for v in squares.values())
    assert values[1] > values[0] * 10                        # the cube instance really used power = 3
    assert demo.ran(demo.cli("run")) == set()


def test_status_lists_instances_and_explains_a_variant_against_the_base(demo):
    demo.manifest(CUBE)
    demo.cli("run", "total")
    status = demo.cli("status").stdout
    rows = {line.split()[0]: line for line in status.splitlines()}
    assert list(rows) == ["numbers", "squares", "total", "numbers:cube", "squares:cube", "total:cube"]
    assert "up-to-date" in rows["numbers:cube"] and "same key as 'numbers' (shared artifact)" in rows["numbers:cube"]
    assert "missing" in rows["squares:cube"]
    assert "never built for variant 'cube'; differs from 'squares': parameters changed: squares.power (2 -> 3)" \
        in rows["squares:cube"]
    assert "missing" in rows["total:cube"] and "upstream 'squares:cube'" in rows["total:cube"]


def test_run_one_instance_builds_only_it_and_its_upstream(demo):
    demo.manifest(CUBE)
    assert demo.ran(demo.cli("run", "total:cube")) == {"numbers:cube", "squares:cube", "total:cube"}
    assert demo.ran(demo.cli("run")) == {"squares", "total"}   # numbers: shared with numbers:cube
    shown = demo.cli("show", "total:cube").stdout
    assert "stage     total" in shown
    assert (demo.root / "artifacts" / "total" / "latest-base@cube.json").is_file()


def test_overrides_are_validated_after_merging_with_one_line_errors(demo):
    demo.manifest(BASE + '\n[variants.big]\n"squares.power" = 9\n')
    err = demo.cli("status", check=False).stderr.strip()
    assert len(err.splitlines()) == 1
    assert "base.toml: variant 'big': squares.power: " in err and "less than or equal to 5" in err
    demo.manifest(BASE + "\n[variants.typo]\nsquares = { powr = 3 }\n")
    err = demo.cli("status", check=False).stderr.strip()
    assert "variant 'typo': squares.powr: unknown key; did you mean 'squares.power'?" in err
    demo.manifest(BASE + "\n[variants.bad]\nsquares = 3\n")
    assert "variant 'bad': squares: " in demo.cli("status", check=False).stderr
    demo.manifest(BASE + '\n[variants."a:b"]\nsquares = { power = 3 }\n')
    assert "variants.a:b: a variant name must match" in demo.cli("status", check=False).stderr


def test_dotted_and_nested_overrides_give_the_same_instance_key(demo):
    keys = []
    for override in ("squares = { power = 3 }", "squares.power = 3", '"squares.power" = 3'):
        demo.manifest(BASE + f"\n[variants.cube]\n{override}\n")
        status = demo.cli("status").stdout
        keys.append(demo.python("from demo_app import APP\nfrom pipeline.engine import Engine\n"
                                "e = Engine(APP, APP.load_manifest('base'))\n"
                                "print(e.params('squares:cube'))").stdout)
        assert "squares:cube" in status
    assert keys[0] == keys[1] == keys[2] and "'squares.power': 3" in keys[0]


def test_unknown_instances_get_the_closest_match(demo):
    demo.manifest(CUBE)
    err = demo.cli("run", "total:cbe", check=False).stderr
    assert "unknown stage instance 'total:cbe' (did you mean 'total:cube'?)" in err and "instances of manifest 'base' ([variants.*]): cube" in err
    assert "unknown stage 'totl' (did you mean 'total'?)" in demo.cli("run", "totl:cube", check=False).stderr
    demo.manifest(BASE)
    assert "manifest 'base' declares no [variants.*]" in demo.cli("run", "total:cube", check=False).stderr


def test_variants_leave_the_base_keys_and_key_parts_unchanged(demo):
    code = ("from demo_app import APP\nfrom pipeline.engine import Engine\ne = Engine(APP, APP.load_manifest('base'))\n"
            "e.app.cache\nprint(e.order)\n"
            "print(sorted(e.key_parts('numbers', {})))\n")
    demo.manifest(BASE)
    demo.cli("run")
    plain = {s: demo.meta(s)["key"] for s in ("numbers", "squares", "total")}
    out = demo.python(code).stdout.splitlines()
    assert out[0] == "['numbers', 'squares', 'total']"
    assert "variants" not in out[1]              # a manifest without variants: the key parts of before
    demo.manifest(TWO)
    assert demo.ran(demo.cli("run")) == {"squares:cube", "total:cube", "total:relabel"}
    assert {s: demo.meta(s)["key"] for s in plain} == plain


def test_a_gathering_stage_consumes_every_variant_once(demo):
    demo.manifest(TWO)
    proc = demo.cli("run", script="demo_variants_app.py")
    assert "compare" in demo.ran(proc) and "compare:cube" not in proc.stderr
    out = json.loads(next((demo.root / "artifacts" / "compare").glob("*/compare.json")).read_text())
    assert out["order"] == ["base", "cube", "relabel"]
    assert out["totals"]["relabel"].startswith("sum=") and out["totals"]["base"].startswith("total=")
    assert out["totals"]["cube"] != out["totals"]["base"]
    assert out["overrides"] == {"cube": {"squares.power": 3}, "relabel": {"total.label": "sum"}}
    status = demo.cli("status", script="demo_variants_app.py").stdout.splitlines()
    assert status[-1].split()[:2] == ["compare", "up-to-date"]
    err = demo.cli("run", "compare:cube", check=False, script="demo_variants_app.py").stderr
    assert "stage 'compare' gathers every variant (deps_all_variants), so it has one instance" in err
    # a renamed variant reruns the gathering stage (its names are in the report), nothing else
    demo.manifest(TWO.replace("variants.relabel", "variants.renamed"))
    assert demo.ran(demo.cli("run", script="demo_variants_app.py")) == {"compare"}
    # gc keeps every instance's artifact: only the comparison of the old names is unreachable
    doomed = demo.cli("gc", "--dry-run", script="demo_variants_app.py").stdout.strip().splitlines()
    assert len(doomed) == 1 and "/artifacts/compare/" in doomed[0]


def test_instances_of_a_stage_without_deps_all_variants_are_refused(demo):
    demo.manifest(CUBE)
    code = ("from demo_app import APP\nfrom pipeline.stage import Context\n"
            "ctx = Context(stage='total', out=None, params={}, manifest=None, inputs={}, mapper=None)\n"
            "try:\n    ctx.instances('squares')\nexcept Exception as exc:\n    print(exc)\n")
    assert "not in its deps_all_variants" in demo.python(code).stdout


def test_variant_reports_go_to_their_own_directory(demo):
    demo.manifest(CUBE)
    code = ("from demo_app import APP\nfrom pipeline.engine import Engine\ne = Engine(APP, APP.load_manifest('base'))\n"
            "print(e.reports_dir('total').relative_to(APP.root), e.reports_dir('total:cube').relative_to(APP.root))\n")
    assert demo.python(code).stdout.split() == ["reports/base", "reports/base/variants/cube"]


def _noop(ctx):
    pass


def test_gathering_stage_declarations_are_checked(tmp_path):
    import pytest
    from pydantic import BaseModel

    from pipeline import App, Stage

    with pytest.raises(ValueError, match="'a' is in both deps and deps_all_variants"):
        Stage("c", _noop, deps=("a",), deps_all_variants=("a",))
    with pytest.raises(ValueError, match="depends on unknown stage 'b'"):
        App(name="t", root=tmp_path, schema=BaseModel, packages=(),
            stages=[Stage("a", _noop), Stage("c", _noop, deps_all_variants=("b",))])
    app = App(name="t", root=tmp_path, schema=BaseModel, packages=(),
              stages=[Stage("c", _noop, deps_all_variants=("b",)), Stage("a", _noop), Stage("b", _noop, deps=("a",)),
                      Stage("d", _noop, deps=("c", "b"))])
    assert app.order == ["a", "b", "c", "d"]        # deps_all_variants order the DAG too
    inst = {i.name: i for i in app.instances(("x", "y"))}
    assert list(inst) == ["a", "b", "a:x", "b:x", "a:y", "b:y", "c", "d", "d:x", "d:y"]
    assert inst["c"].inputs == (("b", "b"), ("b:x", "b:x"), ("b:y", "b:y"))
    assert inst["d:x"].inputs == (("c", "c"), ("b", "b:x"))   # labelled by stage: keys match the base's
