"""Loopback cost of the GR00T protocol next to openpi's, and what `ulap proxy` adds at V decisions.

1. Serialization of one 2x224^2 uint8 observation + state + prompt and its 16x7 reply, per codec:
   openpi msgpack (ulap/remote/wire.py), GR00T "npy" and GR00T "msgpack-numpy" (groot_wire.py).
2. Round trip of one policy call, side by side: RemotePolicy -> PolicyServer (websocket) and
   GrootPolicy -> GrootServer (ZeroMQ REQ/REP, both encodings). The servers run in one separate
   process, serving the dummy policy (ulap/remote/dummy.py, ~0.5 ms: it hashes both images).
3. `ulap proxy` (own process) in front of the openpi server: V-decision latency through the proxy
   vs calling the server directly, for the VLA-only proxy and for VLA-ULAP at rho 1/2 with an
   untrained 2-member ULAP (timing does not depend on the weights); L decisions reported too, for
   our RemotePolicy and for openpi's own WebsocketClientPolicy, beside the local path alone
   (LocalPredictor.predict in this process, same backend and threads), timed in blocks alternating
   with the proxy's calls, once more alone afterwards (`local_path_alone_ms`), and after a pass that
   evicts its weights from the caches (`local_path_after_eviction_ms`).

    .venv/bin/python bench/bench_proxy.py [--n 200] [--backend onnx|torch] [--out results.json]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ulap.remote import groot_wire as gw  # noqa: E402
from ulap.remote import wire  # noqa: E402

H = 16


def observation(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"agentview_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "eye_in_hand_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "prompt": "pick up the red cube", "task": "lift"}


def pcts(ms) -> dict:
    a = np.asarray(ms, dtype=np.float64)
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 3),
            "p90_ms": round(float(np.percentile(a, 90)), 3), "p99_ms": round(float(np.percentile(a, 99)), 3),
            "mean_ms": round(float(a.mean()), 3)}


def timed(call, n: int, before=None) -> list[float]:
    """Milliseconds of n calls; `before()`, if given, runs untimed ahead of each."""
    ms = []
    for _ in range(n):
        if before is not None:
            before()
        t0 = time.perf_counter()
        call()
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms


# ---- 1. serialization -----------------------------------------------------------------------------
def bench_serialization(obs: dict, n: int) -> dict:
    chunk = np.zeros((H, 7), np.float32)
    mapping = gw.load_mapping()
    cases = {
        "openpi": (lambda: wire.encode(wire.to_wire(obs, extras=False)),
                   lambda f: wire.from_wire(wire.decode(f)),
                   lambda: wire.decode(wire.encode({"actions": chunk, "server_timing": {"infer_ms": 1.0}}))),
    }
    for codec in gw.CODECS:
        cases[f"groot_{codec}"] = (
            lambda c=codec: gw.encode({"endpoint": "get_action", "data": {"observation": mapping.observation(obs)}}, c),
            lambda f: mapping.from_observation(gw.decode(f)["data"]["observation"]),
            lambda c=codec: mapping.chunk_from(gw.decode(gw.encode([mapping.action_dict(chunk), {}], c))[0], H))
    out = {}
    for name, (enc, dec, reply) in cases.items():
        t_enc, t_dec, t_all = [], [], []
        for _ in range(n):
            t0 = time.perf_counter()
            frame = enc()
            t1 = time.perf_counter()
            dec(frame)
            t2 = time.perf_counter()
            reply()
            t3 = time.perf_counter()
            t_enc.append((t1 - t0) * 1e3)
            t_dec.append((t2 - t1) * 1e3)
            t_all.append((t3 - t0) * 1e3)
        out[name] = {"request_bytes": len(frame), "encode_request": pcts(t_enc), "decode_request": pcts(t_dec),
                     "request_and_reply_both_ways": pcts(t_all)}
    return out


# ---- servers in their own process ------------------------------------------------------------------
def serve_main() -> int:
    """--serve: openpi PolicyServer + two GrootServers (npy, msgpack-numpy) of the dummy policy."""
    from ulap.remote.dummy import make_dummy
    from ulap.remote.groot import GrootServer
    from ulap.remote.server import PolicyServer

    servers = [PolicyServer(lambda: make_dummy(H)).start()]
    print(f"openpi {servers[0].url}", flush=True)
    for codec in gw.CODECS:
        servers.append(GrootServer(lambda: make_dummy(H), codec=codec).start())
        print(f"groot_{codec} {servers[-1].url}", flush=True)
    sys.stdin.read()   # until the parent closes our stdin
    for s in servers:
        s.stop()
    return 0


def start(cmd: list[str], pattern: str, count: int, stream: str) -> tuple[subprocess.Popen, list[str]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    pipe = proc.stdout if stream == "stdout" else proc.stderr
    found: list[str] = []
    deadline = time.monotonic() + 180
    while len(found) < count and time.monotonic() < deadline:
        line = pipe.readline()
        if not line:
            break
        found += re.findall(pattern, line)
    if len(found) < count:
        proc.kill()
        raise SystemExit(f"{cmd[2:4]} did not start: rc {proc.wait()} {proc.stderr.read()[-800:]}")
    other = proc.stderr if stream == "stdout" else proc.stdout
    for p in (pipe, other):   # drain
        threading.Thread(target=p.read, daemon=True).start()
    return proc, found


def stop(proc: subprocess.Popen) -> None:
    try:
        proc.stdin.close()
    except OSError:
        pass
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


# ---- 2. round trips ------------------------------------------------------------------------------
def round_trip(policy, obs: dict, n: int) -> dict:
    policy.reset("lift", 0)
    for _ in range(20):
        policy.act(obs)
    ms = timed(lambda: policy.act(obs), n)
    policy.close()
    return pcts(ms)


# ---- 3. proxy -------------------------------------------------------------------------------------
def make_train_dir(root: Path) -> str:
    import torch

    from ulap.predictor.model import ULAP, ULAPConfig
    from ulap.training.checkpoint import TrainedMember, save_member
    from ulap.training.dataset import NormStats

    cfg = ULAPConfig(horizon=H, action_dim=7, proprio_dim=8, num_views=2, grid=7, num_tasks=1)
    stats = NormStats((0.0,) * 7, (1.0,) * 7, (0.0,) * 8, (1.0,) * 8, (0.0,) * 7, (1.0,) * 7)
    for k in range(2):
        torch.manual_seed(k)
        save_member(root / "members" / str(k), TrainedMember(cfg, stats, ULAP(cfg).state_dict(), selected_epoch=1))
    (root / "train.json").write_text(json.dumps({"tasks": ["lift"], "members": 2, "encoder": "efficientnet-lite0",
                                                 "grid": 7}))
    return str(root)


def through_proxy(url: str, obs: dict, n: int, local=None, block: int = 20) -> dict:
    """n decisions of one episode via the proxy through each client, our RemotePolicy and openpi's own
    WebsocketClientPolicy (each its own connection and episode), latencies split by the proxy's
    schedule of that connection. The two clients and `local()` (the local path alone, if given) take
    turns in blocks of `block` calls, so the machine's drift, which moved the local path alone by
    several ms between runs measured one after the other, falls on all three alike."""
    import urllib.request

    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from ulap.remote.client import RemotePolicy

    ours = RemotePolicy(url, expected_chunk_length=H)
    ours.reset("lift", 0)
    for _ in range(10):
        ours.act(obs)
    ours.reset("lift", 1)   # a new episode: the schedule starts over
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    theirs = WebsocketClientPolicy(host=host, port=int(port))   # a new connection: a new episode
    frame = wire.to_wire(obs)
    calls = {"ours": lambda: ours.act(obs), "openpi": lambda: theirs.infer(frame)}
    ms: dict[str, list[float]] = {name: [] for name in calls}
    local_ms: list[float] = []
    for first in range(0, n, block):
        k = min(block, n - first)
        for name, call in calls.items():
            ms[name] += timed(call, k)
        if local is not None:
            local_ms += timed(local, k)
    with urllib.request.urlopen(url.replace("ws://", "http://") + "/stats", timeout=10) as resp:
        stats = json.loads(resp.read())
    ours.close()
    theirs._ws.close()
    conns = {"ours": [c for c in stats["connections"] if c["open"] and c["episodes"] == 2][0],
             "openpi": [c for c in stats["connections"] if c["open"] and c["episodes"] == 1
                        and len(c["schedule"]) == n][0]}
    out = {"mode": stats["mode"], "schedule_head": conns["ours"]["schedule"][:8], "openpi_client": {}}
    for name, conn in conns.items():
        where = out if name == "ours" else out["openpi_client"]
        for src in ("V", "L"):
            sel = [m for m, s in zip(ms[name], conn["schedule"]) if s == src]
            if sel:
                where[f"{src}_client_ms"] = pcts(sel)
                where[f"{src}_inside_proxy_ms"] = conn["latency"][src]
    if local_ms:
        out["local_path_interleaved_ms"] = pcts(local_ms)
    return out


def local_call(train_dir: str, backend: str, obs: dict):
    """One LocalPredictor.predict as the proxy builds it (2 members, 1 thread), warmed up."""
    from ulap.jobs.evaluate import local_predictor

    local = local_predictor(train_dir, 2, backend, 1)
    history = np.zeros((H, 7), np.float32)
    views = [obs["agentview_image"], obs["eye_in_hand_image"]]
    for _ in range(10):
        local.predict(views, obs["state"], history, 0)
    return lambda: local.predict(views, obs["state"], history, 0)


def local_path(train_dir: str, backend: str, obs: dict, n: int, block: int = 20) -> dict:
    """LocalPredictor.predict alone, and each call after a pass over 64 MB, which evicts the predictor's
    ~30 MB of weights and activations from this CPU's caches, as another model run between two local
    calls would: n calls of each, in alternating blocks."""
    call = local_call(train_dir, backend, obs)
    junk = np.ones(16 << 20, np.float32)

    def evict():
        junk.__iadd__(1.0)

    warm, evicted = [], []
    for first in range(0, n, block):
        k = min(block, n - first)
        warm += timed(call, k)
        evicted += timed(call, k, evict)
    return {"warm": pcts(warm), "after_eviction": pcts(evicted)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=200, help="calls per latency measurement")
    ap.add_argument("--backend", choices=("onnx", "torch"), default="onnx", help="proxy's local path")
    ap.add_argument("--out", type=Path, default=None, help="write the results JSON here")
    args = ap.parse_args(argv)
    if args.serve:
        return serve_main()
    from ulap.remote.client import RemotePolicy
    from ulap.remote.groot import GrootPolicy

    obs = observation()
    print("serialization ...", file=sys.stderr)
    result = {"observation": "2x224x224x3 uint8 + state[8] float32 + prompt", "cpu_count": os.cpu_count(),
              "serialization": bench_serialization(obs, args.n)}
    servers, urls = start([sys.executable, str(Path(__file__).resolve()), "--serve"],
                          r"(openpi ws://\S+|groot_\S+ tcp://\S+)", 3, "stdout")
    urls = dict(u.split(" ", 1) for u in urls)
    proxies = []
    try:
        print("round trips ...", file=sys.stderr)
        rt = {"openpi_websocket": round_trip(RemotePolicy(urls["openpi"], expected_chunk_length=H), obs, args.n)}
        for codec in gw.CODECS:
            rt[f"groot_zmq_{codec}"] = round_trip(GrootPolicy(urls[f"groot_{codec}"], expected_chunk_length=H),
                                                  obs, args.n)
        result["round_trip"] = rt
        with tempfile.TemporaryDirectory() as tmp:
            train_dir = make_train_dir(Path(tmp))
            runs = {"vla_only_proxy": [], "vla_ulap_proxy_rho0.5": ["--predictor", train_dir, "--rho", "1/2",
                                                                     "--backend", args.backend]}
            result["proxy"] = {"direct_openpi_ms": round_trip(RemotePolicy(urls["openpi"], expected_chunk_length=H),
                                                              obs, args.n)}
            for name, extra in runs.items():
                print(f"{name} ...", file=sys.stderr)
                proc, found = start([sys.executable, "-m", "ulap.deploy.proxy", "--upstream", urls["openpi"],
                                     "--port", "0", *extra], r"via (ws://\S+)", 1, "stderr")
                proxies.append(proc)
                local = local_call(train_dir, args.backend, obs) if name != "vla_only_proxy" else None
                result["proxy"][name] = through_proxy(found[0], obs, args.n, local)
                stop(proc)
            alone = local_path(train_dir, args.backend, obs, args.n)
            result["proxy"]["local_path_alone_ms"] = alone["warm"]
            result["proxy"]["local_path_after_eviction_ms"] = alone["after_eviction"]
            direct = result["proxy"]["direct_openpi_ms"]["p50_ms"]
            for name in runs:
                v = result["proxy"][name]["V_client_ms"]["p50_ms"]
                result["proxy"][name]["V_added_p50_ms"] = round(v - direct, 3)
            ulap = result["proxy"]["vla_ulap_proxy_rho0.5"]
            result["proxy"]["local_path_ms"] = ulap.pop("local_path_interleaved_ms")
            local = result["proxy"]["local_path_ms"]["p50_ms"]   # in blocks between the proxy's calls
            ulap["L_added_p50_ms"] = {"ours": round(ulap["L_client_ms"]["p50_ms"] - local, 3),
                                      "openpi": round(ulap["openpi_client"]["L_client_ms"]["p50_ms"] - local, 3)}
    finally:
        for p in proxies:
            if p.poll() is None:
                stop(p)
        stop(servers)
    text = json.dumps(result, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
