"""MetaWorld MT50 per-item cost: local worker processes vs a two-node Ray cluster, side by side in one run.

The MT50 manifest's `collect` stage (one teacher rollout per item, rendered and written as MCAP) runs
three times into fresh stores: with 2 local workers; on a cluster started here with `ray start --head`
plus a second `ray start --address` node (1 CPU each, the pipeline its client) reading and writing the
shared store by path; and on that cluster with the items' files through Ray's object store
(`--ray-store transfer`). It prints wall time and seconds per item for each (the cluster's include its
connection, code upload and probe, i.e. what a user pays) and checks that the three stores hold the same
bytes. `collect.attempts` is cut to ITEMS_PER_TASK per task; `collect.min_success_rate` is 0 (this
measures time, not success).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
RAY = str(Path(PY).parent / "ray")


def manifest(tmp: Path, per_task: int) -> Path:
    text = (REPO / "manifests" / "metaworld_mt50.toml").read_text()
    text, n = re.subn(r"(?m)^attempts = \d+", f"attempts = {per_task}", text)
    text, m = re.subn(r"(?m)^min_success_rate = [0-9.]+", "min_success_rate = 0.0", text)
    assert n == 1 and m == 1, "bench_cluster: manifests/metaworld_mt50.toml no longer has [collect] attempts / min_success_rate"
    path = tmp / "mt50_bench.toml"
    path.write_text(text)
    return path


def run(store: Path, man: Path, *extra: str) -> dict:
    env = dict(os.environ, ULAP_ARTIFACTS=str(store), ULAP_REPORTS=str(store.parent / "reports"),
               MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), RAY_USAGE_STATS_ENABLED="0")
    proc = subprocess.run([PY, "-m", "stages.cli", "run", "--manifest", str(man), "collect", *extra], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"bench_cluster: {' '.join(extra) or 'local'} failed:\n{proc.stderr[-2000:]}")
    latest = next(store.glob("collect/latest-*.json"))
    key = json.loads(latest.read_text())["key"]
    meta = json.loads((store / "collect" / key[:16] / "manifest.json").read_text())
    volatile = set(meta.get("volatile", ()))
    files = {rel: o["sha256"] for rel, o in meta["outputs"].items() if rel not in volatile}
    items = sum(1 for rel in files if rel.endswith(".mcap"))
    probe = next((line for line in proc.stderr.splitlines() if line.startswith("ray: ")), "")
    return {"wall": meta["wall_s"], "items": items, "files": files, "key": key, "probe": probe}


def start_cluster(base: Path) -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1"]
    subprocess.run([RAY, "start", "--head", "--port", str(port), *common, "--include-dashboard", "false",
                    "--temp-dir", str(base / "t")], env=env, check=True, capture_output=True, timeout=240)
    subprocess.run([RAY, "start", "--address", f"127.0.0.1:{port}", *common], env=env, check=True,
                   capture_output=True, timeout=240)
    return f"127.0.0.1:{port}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-task", type=int, default=2, help="collect items per MT50 task (default 2)")
    args = ap.parse_args()
    base = Path(tempfile.mkdtemp(prefix="rayb", dir="/tmp"))   # short: Ray's socket paths are limited
    try:
        man = manifest(base, args.per_task)
        local = run(base / "local" / "artifacts", man, "--workers", "2")
        address = start_cluster(base)
        try:
            shared = run(base / "shared" / "artifacts", man, "--executor", "ray", "--ray-address", address)
            shipped = run(base / "transfer" / "artifacts", man, "--executor", "ray", "--ray-address", address,
                          "--ray-store", "transfer")
        finally:
            subprocess.run([RAY, "stop", "--force"], capture_output=True, timeout=120)
        print(f"MetaWorld MT50 collect, {local['items']} items ({args.per_task} per task), 2 cores")
        print(f"{'executor':44s} {'wall s':>8s} {'s/item':>8s} {'vs local':>9s}")
        for name, r in (("local, 2 worker processes", local), ("ray, 2 nodes x 1 CPU, shared store", shared),
                        ("ray, 2 nodes x 1 CPU, store via object store", shipped)):
            print(f"{name:44s} {r['wall']:8.1f} {r['wall'] / r['items']:8.3f} {r['wall'] / local['wall']:9.2f}")
        print(f"probe: {shared['probe']}\nprobe: {shipped['probe']}")
        same = local["files"] == shared["files"] == shipped["files"] and local["key"] == shared["key"] == shipped["key"]
        print(f"same key and bytes in all three stores: {same} ({len(local['files'])} files)")
        return 0 if same else 1
    finally:
        shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
