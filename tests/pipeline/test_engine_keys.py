"""What enters a key: normalized code, imported distributions, Python, allowed env vars, data content."""
import json
import platform
import textwrap

BASE = "[numbers]\ncount = 20\nseed = 1\n\n[squares]\npower = 2\n"


def test_comments_docstrings_formatting_keep_cache_real_edit_reruns(demo):
    demo.cli("run")
    lib = demo.root / "demo" / "mathlib.py"
    lib.write_text('"""Module docstring."""\n\n\n# a comment\ndef power(x: int,\n          n: int) -> int:\n'
                   '    """Raise x to the n-th power."""\n    return x ** n  # inline comment\n')
    assert demo.ran(demo.cli("run")) == set()
    assert "stale" not in demo.cli("status").stdout
    lib.write_text(lib.read_text().replace("Raise x", "Compute x"))  # docstring edit
    assert demo.ran(demo.cli("run")) == set()
    lib.write_text(lib.read_text().replace("return x ** n", "return x ** n + 1"))
    assert "code changed: demo/mathlib.py" in demo.cli("status").stdout
    assert demo.ran(demo.cli("run")) == {"squares", "total"}


def fake_distribution(site, version):
    for old in site.glob("fakedist-*.dist-info"):
        for p in old.iterdir():
            p.unlink()
        old.rmdir()
    info = site / f"fakedist-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: fakedist\nVersion: {version}\n")
    (info / "top_level.txt").write_text("fakepkg\n")
    (site / "fakepkg").mkdir(exist_ok=True)
    (site / "fakepkg" / "__init__.py").write_text("")


def test_versions_of_imported_distributions_enter_key(demo, tmp_path):
    site = tmp_path / "site"
    fake_distribution(site, "1.0")
    demo.env["PYTHONPATH"] += f":{site}"
    lib = demo.root / "demo" / "mathlib.py"
    lib.write_text(lib.read_text() + "\n\ndef _lazy():\n    import fakepkg\n    import json\n    return fakepkg, json\n")
    demo.cli("run")
    parts = demo.meta("squares")["parts"]
    assert parts["versions"]["fakedist"] == "1.0" and parts["versions"]["numpy"]  # numpy: App.versions_of
    assert "json" not in json.dumps(parts["versions"])                            # stdlib is not a distribution
    assert "fakedist" not in demo.meta("numbers")["parts"]["versions"]            # numbers does not import it
    assert "fakedist 1.0" in demo.cli("show", "squares").stdout
    fake_distribution(site, "1.1")
    status = demo.cli("status").stdout
    assert "package versions changed: fakedist 1.0 -> 1.1" in status and "numbers  up-to-date" in status
    assert demo.ran(demo.cli("run")) == {"squares"}  # same bytes: total stays cached


def test_key_is_recomputable_from_recorded_parts_and_covers_python(demo):
    demo.cli("run")
    proc = demo.python(textwrap.dedent("""
        import json, pathlib
        from pipeline.hashing import key_of
        for m in sorted(pathlib.Path("artifacts").glob("*/*/manifest.json")):
            meta = json.loads(m.read_text())
            print(m.parent.parent.name, key_of(meta["parts"]) == meta["key"])
    """))
    assert proc.stdout.split() == ["numbers", "True", "squares", "True", "total", "True"]
    parts = demo.meta("squares")["parts"]
    assert parts["python"] == platform.python_version()
    assert parts["env"] == {"DEMO_MODE": None}
    assert parts["entry"] == "demo.stage_squares:run"
    for field in ("host", "created", "wall_s", "pid", "manifest_path"):
        assert field not in json.dumps(parts)


def test_allowed_environment_variables_enter_keys(demo):
    demo.cli("run")
    demo.env["SOME_OTHER_VAR"] = "1"
    assert demo.ran(demo.cli("run")) == set()
    demo.env["DEMO_MODE"] = "fast"
    assert "environment changed: DEMO_MODE (<unset> -> 'fast')" in demo.cli("status").stdout
    assert demo.ran(demo.cli("run")) == {"numbers", "squares", "total"}


def test_data_path_field_enters_key_by_content(demo):
    (demo.root / "labels.txt").write_text("sum\n")
    demo.manifest(BASE + '\n[total]\nlabel_file = "labels.txt"\n')
    demo.cli("run")
    assert (demo.artifact_dir("total") / "total.txt").read_text().startswith("sum=")
    assert "total.label_file" in demo.meta("total")["parts"]["data"]
    (demo.root / "labels.txt").write_text("grand total\n")
    assert "data changed: total.label_file" in demo.cli("status").stdout
    assert demo.ran(demo.cli("run")) == {"total"}
    demo.manifest(BASE + '\n[total]\nlabel_file = "nope.txt"\n')
    proc = demo.cli("run", check=False)
    assert proc.returncode == 2
    line = proc.stderr.strip().splitlines()[-1]
    assert "base.toml: total.label_file: data path 'nope.txt' does not exist" in line


def test_stage_data_paths_enter_key_by_content(demo):
    demo.cli("run")
    assert "demo/weights.txt" in demo.meta("squares")["parts"]["data"]  # absolute path, portable label
    (demo.root / "demo" / "weights.txt").write_text("2\n")
    assert "data changed: demo/weights.txt" in demo.cli("status").stdout
    assert demo.ran(demo.cli("run")) == {"squares", "total"}


def test_directory_data_path_hashes_content(demo):
    d = demo.root / "weights_dir"
    (d / "sub").mkdir(parents=True)
    (d / "a.bin").write_bytes(b"\x00\x01")
    (d / "sub" / "b.bin").write_bytes(b"\x02")
    code = textwrap.dedent("""
        from pathlib import Path
        from demo_app import APP
        from pipeline.engine import Engine
        e = Engine(APP, APP.load_manifest("base"))
        print(e._content_hash(Path("weights_dir")))
    """)
    first = demo.python(code).stdout.strip()
    assert first.startswith("dir:") and demo.python(code).stdout.strip() == first
    (d / "sub" / "b.bin").write_bytes(b"\x03")
    assert demo.python(code).stdout.strip() != first


def test_dynamic_import_with_computed_name_is_refused(demo):
    (demo.root / "demo" / "plugins.py").write_text(
        "import importlib\n\n\ndef load(name):\n    return importlib.import_module('demo.' + name)\n")
    lib = demo.root / "demo" / "mathlib.py"
    lib.write_text("from demo import plugins\n" + lib.read_text())
    proc = demo.cli("run", check=False)
    assert proc.returncode == 2
    line = proc.stderr.strip().splitlines()[-1]
    assert "demo/plugins.py:5" in line and "chosen at run time" in line and "App.dynamic_imports" in line


def test_literal_dynamic_import_is_followed(demo):
    (demo.root / "demo" / "extra.py").write_text("FACTOR = 1\n")
    lib = demo.root / "demo" / "mathlib.py"
    lib.write_text("import importlib\n\n\ndef _extra():\n    return importlib.import_module('demo.extra')\n\n\n"
                   + lib.read_text())
    demo.cli("run")
    assert "demo/extra.py" in demo.meta("squares")["parts"]["code"]
    (demo.root / "demo" / "extra.py").write_text("FACTOR = 2\n")
    assert demo.ran(demo.cli("run")) == {"squares"}


def test_upstream_counts_enter_downstream_keys(demo):
    stage = demo.root / "demo" / "stage_numbers.py"
    stage.write_text(stage.read_text().replace('    ctx.count("numbers", len(values))\n',
                                               '    ctx.count("numbers", len(values))\n    ctx.count("batch", "a")\n'))
    demo.cli("run")
    stage.write_text(stage.read_text().replace('ctx.count("batch", "a")', 'ctx.count("batch", "b")'))
    status = demo.cli("status").stdout
    assert "code changed: demo/stage_numbers.py" in status
    # same numbers.csv, but squares can read counts (ctx.input(...).counts), so they are in its key
    assert demo.ran(demo.cli("run")) == {"numbers", "squares"}
    assert "batch" in demo.meta("squares")["parts"]["input_counts"]["numbers"]
