"""`ulap proxy`: openpi's own client through the VLA-ULAP proxy in front of a PolicyServer; the
schedule, the executed history, episode boundaries, stats, degraded mode, upstream failures, and a
closed-loop evaluation through the proxy that equals the in-process VLA-ULAP rows.

Loopback only; servers bound to port 0 and stopped at the end of each test. The predictor is a
tiny saved train artifact of untrained (seeded) members: the tests need its exact outputs, not
good ones.
"""
import json
import logging
import threading
import urllib.request

import numpy as np
import pytest
import websockets
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

from ulap.control.conditions import Condition
from ulap.control.controllers import HybridController
from ulap.deploy.proxy import ProxyConfig, ProxyServer, cli_main
from ulap.jobs.evaluate import local_predictor, risk_model
from ulap.policies.base import PolicyMetadata
from ulap.remote import wire
from ulap.remote.client import InfrastructureError, RemoteError, RemotePolicy
from ulap.remote.dummy import DummyPolicy, make_dummy
from ulap.remote.server import PolicyServer

H = 16


def make_obs(i=0, size=32):
    rng = np.random.default_rng(i)
    return {"agentview_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "eye_in_hand_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "prompt": "pick up the red cube",
            "task": "lift", "privileged": {"cube_pos": rng.normal(size=3)}}


def reference(obs_list, train_dir, kind, rho, executed, members, seed=0):
    """The in-process VLA-ULAP decisions (HybridController + run_episode's history rule)."""
    vla = DummyPolicy(chunk_length=H)
    vla.reset("lift", seed)
    local = local_predictor(train_dir, members, "torch", 1)
    risk = risk_model(train_dir) if kind == "credit" else None
    ctrl = HybridController(vla, local, Condition("ref", "single", kind, executed, rho, members), 0, risk, "lift")
    executed_actions, chunks, schedule = [], [], ""
    for d, obs in enumerate(obs_list):
        history = np.zeros((H, 7), np.float32)
        if executed_actions:
            past = np.asarray(executed_actions[-H:], np.float32)
            history[H - len(past):] = past
        ctrl.needs_images(d)
        chunk, src = ctrl.decide(d, obs, history)
        chunks.append(np.asarray(chunk, np.float32))
        executed_actions += list(chunk[:executed])
        schedule += src
    return chunks, schedule


@pytest.fixture
def upstream():
    with PolicyServer(lambda: make_dummy(H)) as srv:
        yield srv


def proxy_for(upstream_url, train_dir=None, default_seed=0, **kw):
    cfg = ProxyConfig(upstream=upstream_url, predictor=train_dir, backend="torch", threads=1, **kw)
    return ProxyServer(cfg, default_seed=default_seed)


def get_json(url):
    with urllib.request.urlopen(url, timeout=5) as resp:
        assert resp.status == 200 and resp.headers["Content-Type"] == "application/json"
        return json.loads(resp.read())


def one_line(text):
    text = str(text)
    assert text and "\n" not in text.strip() and len(text) < 900
    return text


# ---- openpi's own client -------------------------------------------------------------------
def test_openpi_client_vla_only_proxy_is_transparent(upstream, caplog):
    obs_list = [make_obs(i) for i in range(3)]
    with caplog.at_level(logging.WARNING, logger="ulap.deploy.proxy"):
        proxy = proxy_for(upstream.url, train_dir=None).start()
    try:
        assert "serving VLA-only" in caplog.text
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        meta = client.get_server_metadata()
        assert meta["chunk_length"] == H and meta["extra"]["proxy"]["mode"] == "vla_only"
        direct = in_process_dummy(obs_list)
        for obs, want in zip(obs_list, direct):
            assert np.array_equal(client.infer(wire.to_wire(obs))["actions"], want)
        client._ws.close()
        stats = get_json(proxy.url.replace("ws://", "http://") + "/stats")
        assert stats["mode"] == "vla_only" and stats["predictor_error"] == "no --predictor given"
        conn = [c for c in stats["connections"] if c["episodes"]][0]
        assert conn["schedule"] == "VVV" and conn["latency"]["V"]["n"] == 3
        with urllib.request.urlopen(proxy.url.replace("ws://", "http://") + "/healthz", timeout=5) as resp:
            assert resp.read() == b"OK\n"
    finally:
        proxy.stop()


def in_process_dummy(obs_list, seed=0):
    pol = DummyPolicy(chunk_length=H)
    pol.reset("lift", seed)
    return [pol.act(o) for o in obs_list]


@pytest.mark.parametrize("executed", [H, 5])
def test_openpi_client_gets_the_fixed_schedule(upstream, train_dir, executed):
    obs_list = [make_obs(i) for i in range(6)]
    want, schedule = reference(obs_list, train_dir, "fixed", "0.5", executed, 2)
    assert schedule == "VLVLVL"   # §3: V first, then the accumulator at rho 1/2
    with proxy_for(upstream.url, train_dir, rho="1/2", executed=executed) as proxy:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        meta = client.get_server_metadata()
        assert meta["needs_images"] is True and meta["extra"]["proxy"]["executed"] == executed
        got = [client.infer(wire.to_wire(o))["actions"] for o in obs_list]
        client._ws.close()
        for g, w in zip(got, want):
            assert np.array_equal(g, w)
        conn = [c for c in proxy.stats_snapshot()["connections"] if c["episodes"]][0]
        assert conn["schedule"] == schedule and conn["decisions"] == {"V": 3, "L": 3}
        assert upstream.counts["requests"] == 3   # L decisions never reach the VLA


def test_reset_message_and_new_connection_start_episodes(upstream, train_dir):
    obs_list = [make_obs(i) for i in range(4)]
    with proxy_for(upstream.url, train_dir, rho="1/2", scheduler="credit", members=1) as proxy:
        want = {s: reference(obs_list, train_dir, "credit", "0.5", H, 1, seed=s) for s in (3, 4)}
        with RemotePolicy(proxy.url, expected_chunk_length=H) as pol:   # sends __reset__ (ulap_reset)
            for seed in (3, 4):
                pol.reset("lift", seed)
                got = [pol.act(o) for o in obs_list]
                assert all(np.array_equal(g, w) for g, w in zip(got, want[seed][0]))
            snap = proxy.stats_snapshot()
            conn = [c for c in snap["connections"] if c["open"] and c["episodes"]][0]
            assert conn["episodes"] == 2 and conn["schedule"] == want[4][1] and conn["task"] == "lift"
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)   # no reset: a new episode
        first = client.infer(wire.to_wire(obs_list[0]))["actions"]
        client._ws.close()
        assert np.array_equal(first, reference(obs_list[:1], train_dir, "credit", "0.5", H, 1)[0][0])
        assert proxy.stats_snapshot()["decisions"]["V"] >= 3
        assert snap["scheduler"] == "credit" and snap["members"] == 1


def test_groot_upstream(train_dir):
    from ulap.remote.groot import GrootServer

    obs_list = [make_obs(i) for i in range(4)]
    want, schedule = reference(obs_list, train_dir, "fixed", "0.5", H, 2)
    with GrootServer(lambda: make_dummy(H)) as groot:
        with proxy_for("groot:" + groot.url, train_dir, rho="1/2") as proxy:
            client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
            assert client.get_server_metadata()["name"] == "vla-ulap(groot:dummy)"
            got = [client.infer(wire.to_wire(o))["actions"] for o in obs_list]
            client._ws.close()
        assert all(np.array_equal(g, w) for g, w in zip(got, want))
        assert groot.counts["actions"] == schedule.count("V") == 2


def test_unloadable_predictor_degrades_to_vla_only(upstream, tmp_path, caplog):
    (tmp_path / "train.json").write_text("{}")
    with caplog.at_level(logging.WARNING, logger="ulap.deploy.proxy"):
        with proxy_for(upstream.url, str(tmp_path)) as proxy:
            with RemotePolicy(proxy.url, expected_chunk_length=H) as pol:
                pol.reset("lift", 0)
                assert np.array_equal(pol.act(make_obs(0)), in_process_dummy([make_obs(0)])[0])
            assert proxy.mode == "vla_only" and "train.json: missing fields ['encoder', 'grid', 'members', 'tasks']" in proxy.predictor_error
    assert "serving VLA-only" in caplog.text


# ---- upstream failures ------------------------------------------------------------------------
def test_upstream_error_is_forwarded_like_openpi(upstream, train_dir):
    with proxy_for(upstream.url, train_dir, rho="1/2") as proxy:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        with pytest.raises(RuntimeError, match="Error in inference server") as info:
            client.infer(wire.to_wire({**make_obs(0), "raise": "boom"}))   # DummyPolicy's error hook
        text = str(info.value).split("\n", 1)[1]
        assert "UpstreamError" in one_line(text) and "boom" in text
        with pytest.raises(websockets.ConnectionClosed) as closed:
            client._ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1011
        with RemotePolicy(proxy.url, expected_chunk_length=H) as pol:
            pol.reset("lift", 0)
            with pytest.raises(RemoteError, match="boom") as info:   # not an infrastructure failure
                pol.act({**make_obs(0), "raise": "boom"})
            one_line(info.value)


def test_upstream_dropping_mid_episode_is_a_clean_error(train_dir):
    upstream = PolicyServer(lambda: make_dummy(H)).start()
    proxy = proxy_for(upstream.url, train_dir, rho="1/2", upstream_timeout=2.0).start()
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        pol = RemotePolicy(proxy.url, expected_chunk_length=H, retries=1, retry_backoff_s=0.05, connect_timeout=3)
        pol.reset("lift", 0)
        client.infer(wire.to_wire(make_obs(0)))   # V
        client.infer(wire.to_wire(make_obs(1)))   # L: local, the upstream is not asked
        pol.act(make_obs(0))
        upstream.stop()
        with pytest.raises(RuntimeError, match="Error in inference server") as info:
            client.infer(wire.to_wire(make_obs(2)))   # V: the upstream is gone
        text = one_line(str(info.value).split("\n", 1)[1])
        assert "UpstreamUnavailable" in text and "unavailable" in text
        with pytest.raises(websockets.ConnectionClosed) as closed:
            client._ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1014   # bad gateway
        pol.act(make_obs(1))   # L decision: still answered locally
        with pytest.raises(InfrastructureError, match="unavailable") as info:   # the evaluator re-runs it
            pol.act(make_obs(2))
        one_line(info.value)
        with pytest.raises(InfrastructureError, match="unreachable") as info:   # new connection: 1013
            RemotePolicy(proxy.url, expected_chunk_length=H, retries=1, retry_backoff_s=0.05)
        one_line(info.value)
        assert get_json(proxy.url.replace("ws://", "http://") + "/stats")["mode"] == "vla_ulap"
    finally:
        proxy.stop()
        upstream.stop()


def test_upstream_unreachable_at_connect_answers_openpi_in_a_frame_it_decodes(train_dir):
    upstream = PolicyServer(lambda: make_dummy(H)).start()
    proxy = proxy_for(upstream.url, train_dir).start()
    try:
        upstream.stop()
        with connect(proxy.url, proxy=None, open_timeout=5) as ws:   # the raw frames: binary, then 1013
            first = ws.recv(timeout=10)
            assert isinstance(first, bytes) and "unreachable" in one_line(wire.decode(first)["error"])
            with pytest.raises(websockets.ConnectionClosed) as closed:
                ws.recv(timeout=5)
            assert closed.value.rcvd.code == 1013
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)   # openpi's own client connects ...
        meta = client.get_server_metadata()
        assert meta["error_code"] == 1013 and "unreachable" in one_line(meta["error"])
        with pytest.raises(websockets.ConnectionClosed) as closed:          # ... and its first call says why
            client.infer(wire.to_wire(make_obs(0)))
        assert closed.value.rcvd.code == 1013 and "unreachable" in closed.value.rcvd.reason
        with pytest.raises(InfrastructureError, match="unreachable") as info:   # ours: an infrastructure failure
            RemotePolicy(proxy.url, expected_chunk_length=H, retries=1, retry_backoff_s=0.05)
        one_line(info.value)
    finally:
        proxy.stop()


def test_frozen_upstream_is_an_openpi_error_then_bad_gateway(train_dir):
    upstream = PolicyServer(lambda: make_dummy(H)).start()
    proxy = proxy_for(upstream.url, train_dir, rho="1/2", upstream_timeout=1.0).start()
    try:
        client = WebsocketClientPolicy(host="127.0.0.1", port=proxy.port)
        with pytest.raises(RuntimeError, match="Error in inference server") as info:
            client.infer(wire.to_wire({**make_obs(0), "delay_s": 5.0}))   # V: the upstream answers too late
        assert "UpstreamUnavailable" in one_line(str(info.value).split("\n", 1)[1])
        with pytest.raises(websockets.ConnectionClosed) as closed:
            client._ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1014
    finally:
        proxy.stop()
        upstream.stop()


# ---- CLI ------------------------------------------------------------------------------------------
def test_cli_serves_until_stopped_and_reports_bad_arguments(upstream, train_dir, capsys):
    stop, seen = threading.Event(), []

    def on_ready(server):
        with RemotePolicy(server.url, expected_chunk_length=H) as pol:
            pol.reset("lift", 0)
            seen.append(pol.act(make_obs(0)))
        stop.set()

    rc = cli_main(["--upstream", upstream.url, "--predictor", train_dir, "--rho", "2/3", "--backend", "torch",
                   "--port", "0", "--executed", "8"], stop_event=stop, on_ready=on_ready)
    assert rc == 0 and seen and seen[0].shape == (H, 7)
    err = capsys.readouterr().err
    assert "rho 2/3, fixed scheduler, 2 member(s), 8 executed per chunk" in err and "stopped" in err
    for argv, needle in ((["--upstream", upstream.url, "--rho", "3/2", "--port", "0"], "rho"),
                         (["--upstream", "ws://127.0.0.1:1", "--port", "0"], "unreachable"),
                         (["--upstream", "http://x", "--port", "0"], "expected ws://"),
                         (["--upstream", upstream.url, "--predictor", train_dir, "--executed", "17",
                           "--backend", "torch", "--port", "0"], "--executed 17")):
        assert cli_main(argv) == 2
        line = capsys.readouterr().err.strip().splitlines()[-1]
        assert line.startswith("ulap proxy: error:") and needle in line


# ---- closed loop: the proxy gives the in-process VLA-ULAP episode -----------------------------
class OpenpiPolicy:
    """openpi's WebsocketClientPolicy as a Policy (what an unchanged openpi robot client does)."""

    def __init__(self, port):
        self.client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        m = self.client.get_server_metadata()
        self.metadata = PolicyMetadata(name=m["name"], chunk_length=m["chunk_length"],
                                       action_low=tuple(m["action_low"]), action_high=tuple(m["action_high"]),
                                       needs_images=m["needs_images"])

    def reset(self, task, seed):
        self.client.reset()   # openpi: nothing is sent

    def act(self, obs):
        return self.client.infer(wire.to_wire(obs))["actions"]


@pytest.mark.slow
@pytest.mark.parametrize("executed", [16, 8])
def test_closed_loop_through_proxy_equals_in_process(train_dir, executed):
    from ulap.control.rollout import PolicyController, run_episode
    from ulap.jobs.envs import env_for
    from ulap.jobs.evaluate import evaluate_episode
    from ulap.policies.robosuite_teacher import Teacher
    from ulap.sim.initial_states import make_initial_states

    rec = make_initial_states("lift", "eval", 1, 5)[0]
    rec["state"] = [float(x) for x in rec["state"]]
    base = {"init": rec, "camera_size": 64, "chunk_length": H, "stride": 4, "train_dir": train_dir,
            "backend": "torch", "threads": 1, "task_index": 0, "save_episode": False}
    ulap_cond = Condition("single_rho0.5", "single", "fixed", executed, "0.5", 1)
    local = evaluate_episode(dict(base, condition=ulap_cond.to_dict(), policy="teacher"))["row"]
    assert set(local["schedule"]) == {"V", "L"}
    with PolicyServer(lambda: Teacher(chunk_length=H)) as teacher:
        cfg = dict(rho="1/2", members=1, executed=executed)
        with proxy_for(teacher.url, train_dir, default_seed=int(rec["seed"]), **cfg) as proxy:
            far = evaluate_episode(dict(base, condition=Condition("vla_only", "vla_only", "vla_only", executed)
                                        .to_dict(), policy="remote:" + proxy.url))["row"]
            conns = [c for c in proxy.stats_snapshot()["connections"] if c["episodes"]]
            assert conns[-1]["schedule"] == local["schedule"]
            keys = ("task", "init_id", "seed", "success", "steps", "decisions", "infra_retries")
            assert {k: far[k] for k in keys} == {k: local[k] for k in keys}
            assert far["vla_calls"] == local["decisions"] and local["local_calls"] == local["schedule"].count("L")
            # openpi's unchanged client (no reset message: the proxy resets with the default seed)
            env = env_for("robosuite", "lift", 64)
            env.reset(int(rec["seed"]))
            res = run_episode(env, PolicyController(OpenpiPolicy(proxy.port)), max_steps=env.spec.max_steps,
                              exec_horizon=executed, history_length=H)
            assert (res.steps, res.success, res.decisions) == (local["steps"], bool(local["success"]),
                                                               local["decisions"])
            assert [c for c in proxy.stats_snapshot()["connections"] if c["episodes"]][-1]["schedule"] == \
                local["schedule"]


def test_a_prompt_names_its_task_through_train_json_instructions(tmp_path):
    """The proxy maps a client's prompt to the predictor's task by the instructions train.json records
    (any benchmark), and a prompt no task has is a one-line error asking for --task."""
    proxy = proxy_for("ws://127.0.0.1:9")             # no predictor: tasks are set by hand below
    proxy.local = object()
    proxy.tasks = ["reach-v3", "push-v3"]
    proxy.instructions = {"reach-v3": "reach the goal", "push-v3": "push the puck to the goal"}
    assert proxy.resolve_task("push the puck to the goal") == ("push-v3", 1)
    assert proxy.resolve_task("reach-v3") == ("reach-v3", 0)
    with pytest.raises(ValueError, match="pass --task"):
        proxy.resolve_task("open the drawer")
