"""Parameters are keyed per declared dotted key, canonicalized by the app, and read-only to stages."""
import textwrap

BASE = "[numbers]\ncount = 20\nseed = 1\n\n[squares]\npower = 2\n"


def one_line(proc, *needles):
    assert proc.returncode != 0, proc.stderr
    assert "Traceback" not in proc.stderr
    line = proc.stderr.strip().splitlines()[-1]
    for n in needles:
        assert n in line, line
    return line


def test_only_declared_keys_enter_the_key(demo):
    demo.cli("run")
    demo.manifest(BASE + 'comment = "retitled"\n')  # squares.comment: declared by no stage
    assert demo.ran(demo.cli("run")) == set()
    assert demo.meta("squares")["parts"]["params"] == {"squares.power": 2, "squares.scale": "1"}
    assert set(demo.meta("numbers")["parts"]["params"]) == {"numbers"}  # sections= shorthand: whole table


def test_reading_an_undeclared_key_fails(demo):
    stage = demo.root / "demo" / "stage_squares.py"
    stage.write_text(stage.read_text().replace('    n, scale = p["power"]', '    p["comment"]\n    n, scale = p["power"]'))
    one_line(demo.cli("run", check=False), "stage 'squares' read parameter 'squares.comment' that it did not declare")
    stage.write_text(stage.read_text().replace('    p["comment"]\n', '    ctx.params["numbers"]\n'))
    one_line(demo.cli("run", check=False), "stage 'squares' read parameter 'numbers' that it did not declare")
    stage.write_text(stage.read_text().replace('    ctx.params["numbers"]\n', '    p.get("comment", "")\n'))
    one_line(demo.cli("run", check=False), "read parameter 'squares.comment'")


def test_parameters_are_read_only(demo):
    stage = demo.root / "demo" / "stage_total.py"
    stage.write_text(stage.read_text().replace('    label = p["label"]\n', '    p["label"] = "x"\n    label = p["label"]\n'))
    one_line(demo.cli("run", check=False), "stage 'total': parameters are read-only")


def test_manifest_is_not_a_back_door(demo):
    stage = demo.root / "demo" / "stage_total.py"
    stage.write_text(stage.read_text().replace('    label = p["label"]\n', '    label = ctx.manifest.name\n'))
    one_line(demo.cli("run", check=False), "stage 'total' read the manifest name", "reads_manifest_name=True")
    stage.write_text(stage.read_text().replace('    label = ctx.manifest.name\n',
                                               '    label = ctx.manifest.data["squares"]["comment"]\n'))
    one_line(demo.cli("run", check=False), "stage 'total' read ctx.manifest.data")


def test_canonicalize_hook_makes_equal_values_one_key(demo):
    demo.manifest(BASE + 'scale = "1/2"\n')
    assert demo.ran(demo.cli("run")) == {"numbers", "squares", "total"}
    demo.manifest(BASE + 'scale = "0.5"\n')
    assert demo.ran(demo.cli("run")) == set()
    assert demo.meta("squares")["parts"]["params"]["squares.scale"] == "1/2"
    demo.manifest(BASE + 'scale = "0.25"\n')
    assert "parameters changed: squares.scale ('1/2' -> '1/4')" in demo.cli("status").stdout
    assert demo.ran(demo.cli("run")) == {"squares", "total"}


def test_declared_keys_are_checked_against_the_schema(demo):
    app = demo.root / "demo_app.py"
    app.write_text(app.read_text().replace('params=("squares.power", "squares.scale")',
                                           'params=("squares.pwr", "squares.scale")'))
    proc = demo.cli("status", check=False)
    assert proc.returncode != 0
    assert "stage 'squares' declares parameter 'squares.pwr'" in proc.stderr and "no key 'squares.pwr'" in proc.stderr


def test_param_view_semantics(demo):
    proc = demo.python(textwrap.dedent("""
        import copy, json, pickle
        from pipeline.errors import PipelineError
        from pipeline.params import params_view
        v = params_view({"a.b": 1, "c": {"d": {"e": [1, {"f": 2}]}}}, "s")
        assert v["a"]["b"] == 1 and v["c"]["d"]["e"][1]["f"] == 2
        assert json.loads(json.dumps(v)) == {"a": {"b": 1}, "c": {"d": {"e": [1, {"f": 2}]}}}
        assert pickle.loads(pickle.dumps(v)) == v and copy.deepcopy(v) == v
        assert v["c"].get("zz", 5) == 5                      # inside a whole table: a plain lookup
        for bad in (lambda: v["a"]["x"], lambda: v["x"], lambda: "x" in v["a"]):
            try:
                bad()
            except PipelineError as exc:
                assert "did not declare" in str(exc), exc
            else:
                raise AssertionError("undeclared read allowed")
        w = dict(v["c"]); w["new"] = 1                         # copies are ordinary dicts
        print("ok")
    """))
    assert proc.stdout.strip() == "ok"
