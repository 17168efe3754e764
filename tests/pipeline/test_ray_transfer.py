"""Items whose store files travel through Ray's object store (pipeline/ray_transfer.py), driven here
without Ray: the object store is a dict, so what the node sees and sends back is checked exactly."""
from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import pytest

from pipeline.ray_transfer import Shipment, rewrite, run_shipped, store_paths


@dataclasses.dataclass(frozen=True)
class Item:
    name: str
    inputs: tuple
    out: Path


def test_rewrite_moves_store_paths_everywhere_and_nothing_else():
    item = {"a": "/s/x/1.bin", "b": ["/s", "/sx/not-under", "/other/s/y"], "c": ("/s/z",), "n": 3,
            "d": Item("/s/name", ("/s/i",), Path("/s/out")), "/s/key": 1}
    moved = rewrite(item, "/s", "/node/tmp")
    assert moved["a"] == "/node/tmp/x/1.bin" and moved["b"] == ["/node/tmp", "/sx/not-under", "/other/s/y"]
    assert moved["c"] == ("/node/tmp/z",) and moved["n"] == 3 and "/node/tmp/key" in moved
    assert moved["d"] == Item("/node/tmp/name", ("/node/tmp/i",), Path("/node/tmp/out"))
    assert rewrite(moved, "/node/tmp", "/s") == item
    assert store_paths(item, "/s") == {"/s/x/1.bin", "/s", "/s/z", "/s/name", "/s/i", "/s/out", "/s/key"}


def work(item):
    """Reads a file and a folder of the store, writes two outputs and names one in its result."""
    src = Path(item["table"]).read_text()
    members = sorted(p.name for p in Path(item["train"]).rglob("*.bin"))
    out = Path(item["out"])
    (out / "sub").mkdir(parents=True, exist_ok=True)
    (out / "sub" / f"{item['i']}.txt").write_text(f"{src}|{','.join(members)}")
    Path(item["log"]).write_text(f"item {item['i']}")
    return {"file": str(out / "sub" / f"{item['i']}.txt"), "saw": item["train"]}


def test_items_run_on_a_private_copy_and_their_outputs_come_back(tmp_path):
    store = tmp_path / "store"
    (store / "encode" / "k1").mkdir(parents=True)
    (store / "encode" / "k1" / "features.csv").write_text("rows")
    for m in ("0", "1"):
        (store / "train" / "k2" / "members" / m).mkdir(parents=True)
        (store / "train" / "k2" / "members" / m / "w.bin").write_bytes(b"w" + m.encode())
    out = store / "evaluate" / ".tmp-k3"
    out.mkdir(parents=True)
    objects, ids = {}, itertools.count()

    def put(value):
        ref = f"ref{next(ids)}"
        objects[ref] = value
        return ref

    ship = Shipment(store, put)
    items = [{"i": i, "table": str(store / "encode" / "k1" / "features.csv"), "train": str(store / "train" / "k2"),
              "out": str(out), "log": str(out / f"log{i}.txt")} for i in range(3)]
    packs = [ship.prepare(item) for item in items]
    assert len(objects) == 3   # the table, the train folder, the (empty) output folder: once each, not per item
    assert ship.bytes_out == len("rows") + 4
    for item, p in zip(items, packs):
        (result, pid_peak), files = run_shipped(lambda it: (work(it), None), item, ship.root, p, objects.get)
        assert not Path(result["saw"]).is_relative_to(tmp_path / "node")   # names are the store's again
        assert result == {"file": str(out / "sub" / f"{item['i']}.txt"), "saw": str(store / "train" / "k2")}
        assert sorted(files) == [f"evaluate/.tmp-k3/log{item['i']}.txt", f"evaluate/.tmp-k3/sub/{item['i']}.txt"]
        assert not (out / f"log{item['i']}.txt").exists()   # the node never wrote into the store
        ship.receive(files)
    assert (out / "sub" / "2.txt").read_text() == "rows|w.bin,w.bin"
    assert (out / "log1.txt").read_text() == "item 1"
    assert ship.bytes_in == sum(len(p.read_bytes()) for p in out.rglob("*") if p.is_file())


def test_the_node_sees_the_store_paths_under_its_own_root(tmp_path):
    store = tmp_path / "store"
    (store / "a").mkdir(parents=True)
    (store / "a" / "x").write_text("1")
    ship = Shipment(store, lambda v: v)
    item = {"x": str(store / "a" / "x")}
    seen = run_shipped(lambda it: it["x"], item, ship.root, ship.prepare(item), lambda ref: ref)
    (path, files) = seen
    assert path == str(store / "a" / "x") and files == {}


def test_an_item_that_writes_an_input_in_place_does_not_spoil_the_next(tmp_path):
    store = tmp_path / "store"
    (store / "in").mkdir(parents=True)
    (store / "in" / "x").write_text("original")
    ship = Shipment(store, lambda v: v)
    item = {"x": str(store / "in" / "x")}
    packs = ship.prepare(item)

    def scribble(it):
        before = Path(it["x"]).read_text()
        with open(it["x"], "w") as fh:   # in place: through the hard link
            fh.write("scribbled")
        return before

    assert run_shipped(scribble, item, ship.root, packs, lambda ref: ref)[0] == "original"
    assert run_shipped(scribble, item, ship.root, packs, lambda ref: ref)[0] == "original"
    assert (store / "in" / "x").read_text() == "original"


def test_a_returned_path_outside_the_store_is_refused(tmp_path):
    ship = Shipment(tmp_path / "store", lambda v: v)
    with pytest.raises(ValueError, match="outside the artifact store"):
        ship.receive({"../escape.txt": b"x"})


def test_folders_of_gone_workers_are_swept_and_live_ones_kept(tmp_path):
    import os
    import subprocess
    import sys

    from pipeline.ray_transfer import sweep_dead

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True).stdout.strip()
    for name in (f"ulap-ship-{gone}-abc-x1", f"ulap-item-{gone}-y2", f"ulap-ship-{os.getpid()}-abc-z3",
                 f"ulap-item-{os.getppid()}-w4", "ulap-encoder-q5"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "f").write_text("x")
    removed = sweep_dead(str(tmp_path))
    assert sorted(p.name for p in removed) == [f"ulap-item-{gone}-y2", f"ulap-ship-{gone}-abc-x1"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [f"ulap-ship-{os.getpid()}-abc-z3", f"ulap-item-{os.getppid()}-w4", "ulap-encoder-q5"])
