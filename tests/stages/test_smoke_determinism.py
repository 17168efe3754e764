"""Fresh runs reproduce every key whatever the worker count: the smoke DAG built from empty stores with the
default workers and with `--workers 1` gives the same key for every stage instance and the same bytes for
every non-volatile file. With ULAP_SMOKE_REFERENCE naming a store that `ulap run --manifest smoke` (default
workers) built from empty, that store is the first of the two (.ci/run builds it anyway)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# the probe's line (a node killed by an earlier test may still be listed for a while: "gone")
CHECKED = r"ray: 2 node\(s\)( \(\d+ listed node\(s\) gone\))?, 2 CPU\(s\), same code \({how}"


def build(store: Path, reports: Path, *args: str) -> None:
    env = dict(os.environ, ULAP_ARTIFACTS=str(store), ULAP_REPORTS=str(reports), MUJOCO_GL="egl")
    proc = subprocess.run([sys.executable, "-m", "stages.cli", "run", "--manifest", "smoke", *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=2400)
    assert proc.returncode == 0, proc.stderr[-2000:]


def artifacts(store: Path) -> dict[str, dict]:
    """stage instance -> {key, files: {rel: sha256} of non-volatile outputs}."""
    out = {}
    for latest in sorted(store.glob("*/latest-smoke*.json")):
        instance = latest.parent.name + latest.name.removeprefix("latest-smoke").removesuffix(".json")
        key = json.loads(latest.read_text())["key"]
        meta = json.loads((latest.parent / key[:16] / "manifest.json").read_text())
        volatile = set(meta.get("volatile", ()))
        out[instance] = {"key": key, "files": {rel: o["sha256"] for rel, o in meta["outputs"].items()
                                               if rel not in volatile}}
    return out


@pytest.mark.slow
def test_smoke_with_one_and_two_workers_gives_identical_keys_and_bytes(tmp_path):
    reference = os.environ.get("ULAP_SMOKE_REFERENCE")
    if reference and Path(reference).is_dir():
        a_store = Path(reference)
    else:
        a_store = tmp_path / "a" / "artifacts"
        build(a_store, tmp_path / "a" / "reports", "--workers", "2")
    build(tmp_path / "b" / "artifacts", tmp_path / "b" / "reports", "--workers", "1")
    a, b = artifacts(a_store), artifacts(tmp_path / "b" / "artifacts")
    assert sorted(a) == sorted(b) and {"collect", "evaluate", "report"} <= set(a)
    assert any("@" in name for name in a)   # the chains' instances (latest-smoke@CHAIN.json) too
    for stage in a:
        assert a[stage]["key"] == b[stage]["key"], f"{stage}: keys differ"
        diff = sorted(rel for rel in set(a[stage]["files"]) | set(b[stage]["files"])
                      if a[stage]["files"].get(rel) != b[stage]["files"].get(rel))
        assert not diff, f"{stage}: non-volatile files differ: {diff[:5]}"


@pytest.mark.slow
def test_smoke_on_a_two_node_ray_cluster_survives_a_killed_node(ray_cluster, tmp_path):
    """The whole smoke DAG on a real two-node Ray
    cluster with the pipeline as its client (its code shipped, checked on both nodes), the second node
    killed mid-evaluate: the run finishes, its lost episodes re-run on the head, or, should their retries
    run out, it fails in one line, publishes nothing, and a rerun finishes. Keys and non-volatile bytes
    equal the local-worker store's."""
    reference = os.environ.get("ULAP_SMOKE_REFERENCE")
    if reference and Path(reference).is_dir():
        ref_store = Path(reference)
    else:
        ref_store = tmp_path / "local" / "artifacts"
        build(ref_store, tmp_path / "local" / "reports", "--workers", "2")
    ray_cluster.ensure_second()
    store, reports = tmp_path / "ray" / "artifacts", tmp_path / "ray" / "reports"
    env = dict(os.environ, ULAP_ARTIFACTS=str(store), ULAP_REPORTS=str(reports), MUJOCO_GL="egl")
    args = [sys.executable, "-m", "stages.cli", "run", "--manifest", "smoke", "--executor", "ray",
            "--ray-address", ray_cluster.address]
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    lines, killed = [], False
    for line in proc.stderr:
        lines.append(line)
        if not killed and line.startswith("[evaluate: episodes]"):
            killed = ray_cluster.kill_node("second")
    rc = proc.wait(timeout=2400)
    err = "".join(lines)
    assert killed, err[-3000:]
    assert re.search(CHECKED.format(how="shipped from this driver"), err), err[-3000:]
    if rc != 0:
        last = [l for l in lines if l.strip()][-1]
        assert last.startswith("ulap: error: ray: evaluate") and "was lost" in last, err[-3000:]
        assert not list(store.glob("evaluate/latest-smoke*.json"))
        build(store, reports, "--executor", "ray", "--ray-address", ray_cluster.address)
    ref, ray = artifacts(ref_store), artifacts(store)
    assert sorted(ray) == sorted(ref) and {"collect", "evaluate", "report"} <= set(ray)
    for stage in ray:
        assert ray[stage]["key"] == ref[stage]["key"], f"{stage}: keys differ on Ray"
        assert ray[stage]["files"] == ref[stage]["files"], f"{stage}: non-volatile files differ on Ray"
