"""Two runs from empty stores in different roots give the same keys and the same bytes."""
import json
import shutil

from conftest import DEMO, DemoProject


def snapshot(demo):
    keys, files, parts = {}, {}, {}
    for m in sorted((demo.root / "artifacts").glob("*/*/manifest.json")):
        meta = json.loads(m.read_text())
        stage = meta["stage"]
        keys[stage] = meta["key"]
        parts[stage] = meta["parts"]
        for rel in meta["outputs"]:
            if rel not in meta["volatile"]:
                files[f"{stage}/{rel}"] = (m.parent / rel).read_bytes()
    return keys, files, parts


def test_two_roots_give_identical_keys_and_bytes(tmp_path):
    runs = []
    for name in ("first-root", "second/nested-root"):
        root = tmp_path / name
        shutil.copytree(DEMO, root, ignore=shutil.ignore_patterns("artifacts", "__pycache__"))
        demo = DemoProject(root)
        (root / "labels.txt").write_text("sum\n")
        demo.manifest("[numbers]\ncount = 30\nseed = 7\n\n[squares]\npower = 3\nscale = '1/3'\n\n"
                      "[total]\nlabel_file = 'labels.txt'\n")
        assert demo.ran(demo.cli("run")) == {"numbers", "squares", "total"}
        runs.append(snapshot(demo))
    (keys_a, files_a, parts_a), (keys_b, files_b, parts_b) = runs
    assert set(keys_a) == {"numbers", "squares", "total"}
    assert keys_a == keys_b
    assert parts_a == parts_b
    assert files_a == files_b and len(files_a) == 3  # numbers.csv, squares.json, total.txt (timing.txt is volatile)
