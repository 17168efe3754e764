"""Ray: a local Ray started by the pipeline, and an existing multi-node cluster with the pipeline as its
client (pipeline/ray_cluster.py): code shipped and checked, the store checked, items lost with a node
retried and their results unchanged."""
from __future__ import annotations

import os
import re
import sys
import threading
import time
from pathlib import Path

import pytest

from pipeline.errors import PipelineError
from pipeline.executors import Executor
from pipeline.ray_cluster import Deployment, code_fingerprint, verdict

ROOT = Path(__file__).resolve().parents[2]
# the probe's line (a node killed by an earlier test may still be listed for a while: "gone")
CHECKED = r"ray: 2 node\(s\)( \(\d+ listed node\(s\) gone\))?, 2 CPU\(s\), same code \({how}"


def test_verdict_names_the_node_and_what_differs():
    ok = {"token": "t", "code": "c" * 64, "versions": {"torch": "2.13.0"}}
    store = Path("/shared/artifacts")
    assert verdict("n1", ok, "c" * 64, {"torch": "2.13.0"}, "t", store) is None
    why = verdict("n1", dict(ok, token="unreadable: No such file or directory"), "c" * 64, {"torch": "2.13.0"}, "t", store)
    assert why.startswith("ray: node n1 does not see the artifact store at /shared/artifacts") and "\n" not in why
    why = verdict("n1", dict(ok, versions={"torch": "2.12.0"}), "c" * 64, {"torch": "2.13.0"}, "t", store)
    assert "n1 has torch 2.12.0, this driver 2.13.0" in why
    why = verdict("n1", dict(ok, versions={}), "c" * 64, {"torch": "2.13.0"}, "t", store)
    assert "torch absent, this driver 2.13.0" in why
    why = verdict("n1", dict(ok, code="d" * 64), "c" * 64, {"torch": "2.13.0"}, "t", store)
    assert "runs other code than this driver (fingerprint dddddddddddd vs cccccccccccc)" in why


def test_code_fingerprint_follows_every_module_byte(tmp_path, monkeypatch):
    pkg = tmp_path / "fpkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "m.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    a = code_fingerprint(["fpkg"])
    assert a == code_fingerprint(["fpkg"])
    (pkg / "sub" / "m.py").write_text("X = 1  # a comment is a byte too\n")
    assert code_fingerprint(["fpkg"]) != a
    assert code_fingerprint(["no_such_package_here"]) != code_fingerprint(["fpkg"])


def square_slowly(item):
    """x squared after a nap; with `marks`, first leaves `<marks>/<x>.<node id>` to say where it runs."""
    if item.get("marks"):
        import ray

        Path(item["marks"], f"{item['x']}.{ray.get_runtime_context().get_node_id()}").touch()
    time.sleep(item["sleep"])
    return item["x"] ** 2


def kill_when_busy(cluster, marks: Path, done: list) -> threading.Thread:
    """Kill the second node once an item has started there (its mark is written)."""
    import ray

    def watch():
        deadline = time.time() + 120
        while time.time() < deadline:
            if ray.is_initialized():
                second = [n["NodeID"] for n in ray.nodes() if n.get("Alive") and "second" in n.get("Resources", {})]
                if second and any(p.suffix == "." + second[0] for p in marks.glob("*.*")):
                    done.append(cluster.kill_node("second"))
                    return
            time.sleep(0.2)
        done.append(False)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


@pytest.fixture
def by_value():
    """Functions of this test module travel to Ray workers by value (the workers cannot import tests/)."""
    ray = pytest.importorskip("ray")
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def deployment(store: Path, ship: bool, code_root: Path = ROOT, store_mode: str = "auto") -> Deployment:
    return Deployment(code_root=code_root, packages=("pipeline",), store_dir=store, ship_code=ship,
                      versions=lambda: {"numpy": __import__("numpy").__version__}, store_mode=store_mode)


def read_and_write(item):
    """Reads an input file of the store, writes an output file into the stage's folder; says on which node
    and under which path it ran."""
    import ray

    text = Path(item["input"]).read_text()
    time.sleep(item["sleep"])
    Path(item["out"], f"{item['x']}.txt").write_text(f"{text}:{item['x'] ** 2}")
    return {"x": item["x"], "node": ray.get_runtime_context().get_node_id(), "out": item["out"],
            "ran_under_store": item["input"].startswith(item["store"].removeprefix("@"))}


def store_items(store: Path, n: int, sleep: float = 0.0) -> list[dict]:
    (store / "encode").mkdir(parents=True, exist_ok=True)
    (store / "encode" / "table.txt").write_text("rows")
    (store / "evaluate" / ".tmp").mkdir(parents=True, exist_ok=True)
    return [{"x": x, "sleep": sleep, "store": f"@{store}", "input": str(store / "encode" / "table.txt"),
             "out": str(store / "evaluate" / ".tmp")} for x in range(n)]


@pytest.mark.slow
def test_items_files_travel_through_the_object_store_and_land_in_the_store(ray_cluster, by_value, tmp_path, capsys):
    """--ray-store transfer: every item runs on a private copy of the store paths it names (never the
    store itself), and what it wrote arrives at its path in the store."""
    ray_cluster.ensure_second()
    store = tmp_path / "store"
    items = store_items(store, 4)
    ex = Executor("ray", ray_address=ray_cluster.address)
    ex.deployment = deployment(store, ship=True, store_mode="transfer")
    try:
        out = ex.map(read_and_write, items)
    finally:
        ex.close()
    assert [r["x"] for r in out] == [0, 1, 2, 3] and all(r["out"] == str(store / "evaluate" / ".tmp") for r in out)
    assert not any(r["ran_under_store"] for r in out)
    assert sorted(p.name for p in (store / "evaluate" / ".tmp").iterdir()) == ["0.txt", "1.txt", "2.txt", "3.txt"]
    assert (store / "evaluate" / ".tmp" / "3.txt").read_text() == "rows:9"
    assert "items' store files travel through Ray's object store (--ray-store transfer)" in capsys.readouterr().err


@pytest.mark.slow
def test_a_node_that_does_not_see_the_store_gets_its_files_through_the_object_store(ray_cluster, by_value, tmp_path,
                                                                                 capsys):
    """A third node whose view of the store's folder is an empty tmpfs: `auto` says so in one line and
    ships the items' files, `shared` refuses that node in one line."""
    ray_cluster.ensure_second()
    hidden = ray_cluster.base / "shared"
    if not ray_cluster.start_blind(hidden):
        pytest.skip("mount namespaces are not permitted here (unshare --mount)")
    try:
        store = hidden / "store"
        ex = Executor("ray", ray_address=ray_cluster.address)
        ex.deployment = deployment(store, ship=True, store_mode="shared")
        try:
            with pytest.raises(PipelineError, match=r"^ray: node [0-9.]+ \([0-9a-f]{8}\) does not see the artifact "
                                                    r"store at .*--ray-store auto or transfer"):
                ex.map(read_and_write, store_items(store, 2))
        finally:
            ex.close()
        items = store_items(store, 9, sleep=2.0)
        ex = Executor("ray", ray_address=ray_cluster.address)
        ex.deployment = deployment(store, ship=True)
        try:
            out = ex.map(read_and_write, items)
        finally:
            ex.close()
        err = capsys.readouterr().err
        assert re.search(r"ray: 3 node\(s\).*1 do not see the artifact store at .*: items' store files travel "
                         r"through Ray's object store", err), err[-2000:]
        assert sorted(p.name for p in (store / "evaluate" / ".tmp").iterdir()) == [f"{x}.txt" for x in range(9)]
        assert [(store / "evaluate" / ".tmp" / f"{x}.txt").read_text() for x in range(9)] == \
            [f"rows:{x * x}" for x in range(9)]
        assert len({r["node"] for r in out}) == 3   # the blind node ran items too
    finally:
        ray_cluster.kill_node("blind")


@pytest.mark.slow
def test_a_local_ray_started_by_the_pipeline_maps_in_item_order(ray_cluster, by_value):
    """Its own local Ray, even with a `ray start` cluster running on this machine (which a bare
    `ray.init()` would join, and refuse `num_cpus` for)."""
    ex = Executor("ray", workers=2)
    try:
        assert ex.map(square_slowly, [{"x": x, "sleep": 0.0} for x in range(7)]) == [x * x for x in range(7)]
        import ray

        assert ray.cluster_resources().get("CPU") == 2 and "second" not in ray.cluster_resources()
    finally:
        ex.close()


@pytest.mark.slow
def test_workers_with_other_code_are_refused_and_shipped_code_is_checked(ray_cluster, by_value, tmp_path, capsys):
    """Shipping a modified copy of the package makes the workers' code differ from this driver's: refused
    in one line before any item; the driver's own copy ships and passes, and so does the copy the nodes
    import themselves (`--ray-code installed`: here the checkout, as the nodes run from this machine)."""
    ray_cluster.ensure_second()
    items = [{"x": x, "sleep": 0.0} for x in range(4)]
    ex = Executor("ray", ray_address=ray_cluster.address)
    ex.deployment = deployment(tmp_path / "store", ship=True, code_root=ray_cluster.other)
    try:
        with pytest.raises(PipelineError, match=r"^ray: node [0-9.]+ \([0-9a-f]{8}\) runs other code than this "
                                                r"driver .*ship its code"):
            ex.map(square_slowly, items)
    finally:
        ex.close()
    for ship in (True, False):
        ex = Executor("ray", ray_address=ray_cluster.address)
        ex.deployment = deployment(tmp_path / "store", ship=ship)
        try:
            assert ex.map(square_slowly, items) == [0, 1, 4, 9]
        finally:
            ex.close()
    err = capsys.readouterr().err
    assert re.search(CHECKED.format(how="shipped from this driver"), err), err[-3000:]
    assert re.search(CHECKED.format(how="installed on the cluster"), err), err[-3000:]
    assert f"all see the artifact store at {tmp_path / 'store'}" in err
    assert not list((tmp_path / "store").glob(".ray-probe-*"))   # the probe's token file is gone


@pytest.mark.slow
def test_items_lost_with_a_killed_node_are_retried_and_results_unchanged(ray_cluster, by_value, tmp_path):
    ray_cluster.ensure_second()
    marks = tmp_path / "marks"
    marks.mkdir()
    items = [{"x": x, "sleep": 2.0, "marks": str(marks)} for x in range(6)]
    ex = Executor("ray", ray_address=ray_cluster.address)
    ex.deployment = deployment(tmp_path / "store", ship=True)
    killed: list = []
    kill_when_busy(ray_cluster, marks, killed)
    try:
        assert ex.map(square_slowly, items) == [x * x for x in range(6)]
    finally:
        ex.close()
    assert killed == [True] and ray_cluster.raylet("second") is None


@pytest.mark.slow
def test_retries_spent_fail_in_one_line(ray_cluster, by_value, tmp_path):
    ray_cluster.ensure_second()
    marks = tmp_path / "marks"
    marks.mkdir()
    ex = Executor("ray", ray_address=ray_cluster.address, ray_retries=0)
    ex.deployment = deployment(tmp_path / "store", ship=True)
    items = [{"x": x, "sleep": 8.0, "marks": str(marks)} for x in range(2)]   # one on each node
    killed: list = []
    kill_when_busy(ray_cluster, marks, killed)
    try:
        with pytest.raises(PipelineError, match=r"^ray: items item \d was lost 1 times \(\w+: .*nothing was published"):
            ex.map(square_slowly, items)
    finally:
        ex.close()
    assert killed == [True]
