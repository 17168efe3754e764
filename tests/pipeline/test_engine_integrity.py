"""Only intact artifacts are reused or read: recorded sha256 checked through the stat cache."""
import json

BASE = "[numbers]\ncount = 20\nseed = 1\n\n[squares]\npower = 2\n"


def flip_byte(path, at=3):
    data = bytearray(path.read_bytes())
    data[at] ^= 0x01
    path.write_bytes(bytes(data))


def test_same_size_byte_flip_is_named_by_status_and_rebuilt(demo):
    demo.cli("run")
    target = demo.artifact_dir("squares") / "squares.json"
    original = target.read_bytes()
    flip_byte(target)
    assert len(target.read_bytes()) == len(original)
    status = demo.cli("status").stdout
    rows = dict(line.split(None, 1) for line in status.splitlines())
    assert rows["squares"].startswith("invalid") and "squares.json" in rows["squares"] and "changed" in rows["squares"]
    assert rows["numbers"].startswith("up-to-date") and "total" in rows  # the full table
    proc = demo.cli("run")
    assert demo.ran(proc) == {"squares"}  # rebuilt to the same bytes: total stays cached
    assert "invalid artifact" in proc.stderr and ".trash" in proc.stderr
    assert target.read_bytes() == original
    (aside,) = list((demo.root / "artifacts" / ".trash").iterdir())
    assert (aside / "squares.json").read_bytes() != original  # the damaged copy is kept, not lost
    assert "up-to-date" in demo.cli("status").stdout and "invalid" not in demo.cli("status").stdout


def test_appended_byte_does_not_block_force(demo):
    demo.cli("run")
    target = demo.artifact_dir("squares") / "squares.json"
    with open(target, "ab") as f:
        f.write(b"x")
    assert "squares  invalid" in demo.cli("status").stdout
    assert demo.ran(demo.cli("run", "--force", "squares")) == {"squares"}
    assert demo.cli("verify").returncode == 0


def test_flipped_byte_in_upstream_input_is_never_read(demo):
    demo.cli("run")
    target = demo.artifact_dir("numbers") / "numbers.csv"
    flip_byte(target, at=2)
    status = demo.cli("status").stdout
    assert "numbers  invalid" in status and "numbers.csv" in status
    assert "upstream 'numbers' is invalid" in status.splitlines()[1]  # squares
    # a downstream stage is not built on the damaged input
    proc = demo.cli("run", "squares", "--only", "--force", "squares", check=False)
    assert proc.returncode == 2 and "upstream 'numbers' is invalid" in proc.stderr and "numbers.csv" in proc.stderr
    # a full run rebuilds numbers first; its bytes are back, so downstream keys are unchanged
    assert demo.ran(demo.cli("run")) == {"numbers"}
    assert demo.cli("verify").returncode == 0


def test_stat_cache_records_published_hashes(demo):
    demo.cli("run")
    cache = json.loads((demo.root / "artifacts" / ".cache" / "stat.json").read_text())
    for stage in ("numbers", "squares", "total"):
        meta = demo.meta(stage)
        for rel, o in meta["outputs"].items():
            entry = cache["files"][str(demo.artifact_dir(stage) / rel)]
            assert entry[0] == o["size"] and entry[-1] == o["sha256"]


def test_volatile_file_is_not_an_input(demo):
    (demo.root / "demo" / "stage_total.py").write_text(
        "def run(ctx):\n    ctx.input('squares')\n    (ctx.out / 't.txt').write_text('x')\n")
    stage = demo.root / "demo" / "stage_squares.py"
    stage.write_text(stage.read_text() + "\n\ndef _timing(ctx):\n    return ctx.input('numbers').file('timing.txt')\n")
    stage.write_text(stage.read_text().replace("    p = ctx.params[\"squares\"]\n",
                                               "    p = ctx.params[\"squares\"]\n    _timing(ctx)\n"))
    proc = demo.cli("run", check=False)
    assert proc.returncode == 2
    assert "'timing.txt' is a timing file of 'numbers', not an input" in proc.stderr.strip().splitlines()[-1]


def test_status_after_artifact_removed_by_hand(demo):
    import shutil

    demo.cli("run")
    key = demo.meta("squares")["key"]
    shutil.rmtree(demo.artifact_dir("squares"))
    status = demo.cli("status").stdout
    row = next(line for line in status.splitlines() if line.startswith("squares"))
    assert "missing" in row and f"artifact removed from the store (last built key {key[:16]}" in row
    assert "never built" not in status
    demo.manifest(BASE.replace("power = 2", "power = 3"), name="other")
    other = demo.cli("status", "--manifest", "other").stdout
    assert "squares  missing     never built for this manifest" in other


def test_stat_cache_merges_writers_and_skips_racy_files(tmp_path):
    import os
    import time

    from pipeline.hashing import sha256_file
    from pipeline.statcache import StatCache

    store = tmp_path / "cache" / "stat.json"
    old = time.time() - 60
    files = []
    for name in ("a", "b"):
        p = tmp_path / name
        p.write_text(name)
        os.utime(p, (old, old))
        files.append(p)
    one, two = StatCache(store), StatCache(store)   # two processes' views of one store
    assert one.sha256(files[0]) == sha256_file(files[0])
    assert two.sha256(files[1]) == sha256_file(files[1])
    one.save()
    two.save()                                        # merges over what `one` wrote
    assert set(json.loads(store.read_text())["files"]) == {str(files[0]), str(files[1])}
    fresh = tmp_path / "fresh"
    fresh.write_text("x")                             # modified just now: hashed, not cached
    three = StatCache(store)
    three.sha256(fresh)
    three.save()
    assert str(fresh) not in json.loads(store.read_text())["files"]
    store.write_text("{not json")                     # a damaged cache is an empty cache
    assert StatCache(store).sha256(files[0]) == sha256_file(files[0])
