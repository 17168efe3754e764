"""Wire format, interop with openpi-client in both directions, RemotePolicy, ulap serve CLI.

Loopback only; every server bound to port 0 and stopped at the end of its test.
"""
import asyncio
import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
import websockets
from hypothesis import given, settings
from hypothesis import strategies as st
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.asyncio.server import serve

from ulap.cli.serve import cli_main
from ulap.remote import wire
from ulap.remote.client import (
    InfrastructureError,
    RemoteError,
    RemoteMismatchError,
    RemotePolicy,
)
from ulap.remote.dummy import DummyPolicy, make_dummy
from ulap.remote.server import PolicyServer


def make_obs(i=0):
    rng = np.random.default_rng(i)
    return {"agentview_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "eye_in_hand_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "prompt": "lift the cube",
            "task": "lift", "privileged": {"cube_pos": rng.normal(size=3), "phase": 2, "z": 0.1}}


def in_process(obs_list, task, seed, meta=None):
    pol = DummyPolicy()
    pol.reset(task, seed)
    return [pol.act(o) for o in obs_list]


# ---- wire ------------------------------------------------------------------------------------
SAMPLES = [
    {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.zeros((2, 2, 3), np.uint8)},
    {"i": np.int64(-3), "f": np.float32(0.25), "t": np.bool_(True), "h": np.float16(1.5)},
    {"nested": {"x": [1, 2.5, "s"], "y": np.array([True, False])}, "p": "prompt", "n": None},
    {"u": np.array(["ab", "c"]), "e": np.zeros((0, 7), np.float64), "big": np.uint64(2**63)},
    {"nc": np.arange(20, dtype=np.int16).reshape(4, 5)[:, ::2]},   # non-contiguous view
]


@pytest.mark.parametrize("msg", SAMPLES)
def test_wire_bytes_identical_to_openpi_and_roundtrip(msg):
    ours = wire.encode(msg)
    assert ours == msgpack_numpy.packb(msg)
    back = wire.decode(msgpack_numpy.packb(msg))
    theirs = msgpack_numpy.unpackb(ours)
    for key in msg:
        _assert_same(back[key], msg[key], writable=True)
        _assert_same(theirs[key], msg[key])   # openpi's arrays are read-only views


def _assert_same(got, want, writable=False):
    if isinstance(want, dict):
        assert set(got) == set(want)
        for k in want:
            _assert_same(got[k], want[k], writable)
    elif isinstance(want, (np.ndarray, np.generic)):
        assert type(got) is type(want) and got.dtype == want.dtype
        assert np.array_equal(got, want)
        if isinstance(want, np.ndarray):
            assert got.shape == want.shape and (got.flags.writeable or not writable)
    else:
        assert got == want


@settings(max_examples=60, deadline=None)
@given(dtype=st.sampled_from(["<f4", "<f8", "<f2", "|u1", "<i2", "<i8", "<u4", "|b1"]),
       shape=st.lists(st.integers(0, 5), max_size=3), seed=st.integers(0, 2**16))
def test_wire_roundtrip_property(dtype, shape, seed):
    raw = np.random.default_rng(seed).bytes(int(np.prod(shape)) * np.dtype(dtype).itemsize)
    arr = np.frombuffer(raw, dtype=dtype).reshape(shape)
    back = wire.decode(wire.encode({"x": arr}))["x"]
    assert back.dtype == arr.dtype and back.shape == arr.shape
    assert back.tobytes() == arr.tobytes()   # bitwise, NaN payloads included


@pytest.mark.parametrize("bad", [np.array([object()], dtype=object),
                                 np.zeros(2, dtype=[("a", "<f4"), ("b", "<i4")]),
                                 np.zeros(2, dtype="V4"), np.zeros(2, np.complex64),
                                 np.zeros(2, "datetime64[s]"), {1, 2}])
def test_wire_refuses_unsafe_values_on_encode(bad):
    with pytest.raises(wire.WireError) as info:
        wire.encode({"x": bad})
    assert "\n" not in str(info.value)


def _tagged(dtype, data, shape):
    return msgpack.packb({"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype,
                                b"shape": shape}}, use_bin_type=True)


@pytest.mark.parametrize("frame, needle", [
    (_tagged("|O", b"\0" * 8, [1]), "not allowed"),
    (_tagged("<f4,<i4", b"\0" * 8, [1]), "not allowed"),
    (_tagged("|V8", b"\0" * 8, [1]), "not allowed"),
    (_tagged("<c8", b"\0" * 8, [1]), "not allowed"),
    (_tagged("<f4", b"\0" * 7, [2]), "expected 8"),
    (_tagged("<f4", b"\0" * 8, [-2, -1]), "shape"),
    (_tagged("<f4", "text", [1]), "must be bytes"),
    (b"\xc1\xc1\xc1", "not a valid msgpack"),
    (msgpack.packb([1, 2, 3]), "must be a map"),
    (msgpack.packb({"x": {b"__npgeneric__": True, b"data": [1], b"dtype": "<f4"}}), "type list"),
])
def test_wire_decode_validates(frame, needle):
    with pytest.raises(wire.WireError, match=needle) as info:
        wire.decode(frame)
    assert "\n" not in str(info.value)


def test_wire_decode_accepts_str_tags():
    frame = msgpack.packb({"x": {"__ndarray__": True, "data": np.arange(3, dtype="<i4").tobytes(),
                                 "dtype": "<i4", "shape": [3]}})
    assert np.array_equal(wire.decode(frame)["x"], [0, 1, 2])


def test_to_wire_from_wire_roundtrip():
    obs = make_obs(1)
    msg = wire.to_wire(obs)
    assert set(msg) == {"observation/image", "observation/wrist_image", "observation/state",
                        "prompt", "task", "privileged/cube_pos", "privileged/phase",
                        "privileged/z"}
    back = wire.from_wire(wire.decode(wire.encode(msg)))
    assert set(back) == set(obs)
    assert np.array_equal(back["privileged"]["cube_pos"], obs["privileged"]["cube_pos"])
    assert back["privileged"]["phase"] == 2 and type(back["privileged"]["z"]) is float
    assert np.array_equal(back["agentview_image"], obs["agentview_image"])
    assert set(wire.to_wire(obs, extras=False)) == {"observation/image", "observation/wrist_image",
                                                    "observation/state", "prompt"}
    with pytest.raises(wire.WireError, match="collides"):
        wire.to_wire({"observation/state": np.zeros(8)})


# ---- our server, openpi's client --------------------------------------------------------------
def test_openpi_client_gets_correct_chunks_from_our_server():
    obs_list = [make_obs(i) for i in range(4)]
    with PolicyServer(make_dummy) as server:
        client = WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        try:
            meta = client.get_server_metadata()
            assert meta["chunk_length"] == 8 and meta["action_dim"] == 7
            # openpi clients never reset: the server resets with (task, default seed 0) first.
            want = in_process(obs_list, "lift", 0)
            for obs, w in zip(obs_list, want):
                reply = client.infer(wire.to_wire(obs))
                assert reply["actions"].dtype == np.float32
                assert np.array_equal(reply["actions"], w)
                assert reply["server_timing"]["infer_ms"] >= 0
            assert "prev_total_ms" in reply["server_timing"]
        finally:
            client._ws.close()


def test_health_check_on_same_port():
    with PolicyServer(make_dummy) as server:
        url = server.url.replace("ws://", "http://") + "/healthz"
        with urllib.request.urlopen(url, timeout=5) as resp:
            assert resp.status == 200 and resp.read() == b"OK\n"


# ---- our client, a minimal server written from the protocol -----------------------------------
class MiniServer:
    """openpi-protocol server from the docs only: raw websockets + msgpack, no ulap code."""

    def __init__(self, reply):
        self.reply, self.requests, self.port = reply, [], None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(10)
        return self

    def __exit__(self, *exc):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)

    async def _main(self):
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._handler, "127.0.0.1", 0, compression=None, max_size=None) as s:
            self.port = s.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    async def _handler(self, ws):
        await ws.send(msgpack.packb({"note": "plain openpi server"}))
        try:
            while True:
                req = msgpack.unpackb(await ws.recv())
                self.requests.append(req)
                out = self.reply(req)
                if isinstance(out, str):   # error: text frame, then close 1011
                    await ws.send(out)
                    await ws.close(code=1011, reason="internal error")
                    return
                await ws.send(out)
        except websockets.ConnectionClosed:
            pass


def _actions_frame(req, rows=10):
    state = req["observation/state"]
    arr = np.frombuffer(state[b"data"], dtype=state[b"dtype"]).astype(np.float64)
    actions = np.tile(arr[:7], (rows, 1)) + np.arange(rows)[:, None]
    return msgpack.packb({"actions": {b"__ndarray__": True, b"data": actions.tobytes(),
                                      b"dtype": actions.dtype.str, b"shape": list(actions.shape)},
                          "server_timing": {"infer_ms": 1.0}}, use_bin_type=True)


def test_remote_policy_talks_to_minimal_server():
    with MiniServer(_actions_frame) as srv:
        url = f"ws://127.0.0.1:{srv.port}"
        with pytest.raises(RemoteMismatchError, match="no chunk_length"):
            RemotePolicy(url)
        with RemotePolicy(url, expected_chunk_length=5, truncate_chunk=True) as pol:
            assert pol.metadata.chunk_length == 5 and not pol.metadata.extra["ulap_server"]
            pol.reset("lift", 1)   # plain server: local only, nothing sent
            obs = make_obs(2)
            chunk = pol.act(obs)
            assert chunk.dtype == np.float32 and chunk.shape == (5, 7)
            want = np.tile(obs["state"][:7].astype(np.float64), (5, 1)) + np.arange(5)[:, None]
            assert np.array_equal(chunk, want.astype(np.float32))
            # a plain server gets only the openpi keys, in wire names
            assert set(srv.requests[0]) == {"observation/image", "observation/wrist_image",
                                            "observation/state", "prompt"}
            assert srv.requests[0]["prompt"] == "lift the cube"
            assert pol.stats["calls"] == 1 and pol.stats["server_infer_ms_mean"] == 1.0
        with RemotePolicy(url, expected_chunk_length=5) as pol:
            with pytest.raises(RemoteMismatchError, match=r"shape \(10, 7\)"):
                pol.act(make_obs(0))


def test_remote_policy_server_error_raises_and_is_not_resent():
    with MiniServer(lambda req: "Traceback (most recent call last):\n  boom\nValueError: x") as srv:
        with RemotePolicy(f"ws://127.0.0.1:{srv.port}", expected_chunk_length=4) as pol:
            with pytest.raises(RemoteError, match="Traceback") as info:
                pol.act(make_obs(0))
            assert "\n" not in str(info.value)
            assert len(srv.requests) == 1 and pol.stats["retries"] == 0


@pytest.mark.parametrize("reply, needle", [
    (lambda req: b"\xc1 not msgpack", "malformed reply"),
    (lambda req: msgpack.packb({"nothing": 1}), "no 'actions'"),
])
def test_remote_policy_malformed_reply_is_infrastructure(reply, needle):
    with MiniServer(reply) as srv:
        with RemotePolicy(f"ws://127.0.0.1:{srv.port}", expected_chunk_length=4) as pol:
            with pytest.raises(InfrastructureError, match=needle):
                pol.act(make_obs(0))


# ---- RemotePolicy on our server ---------------------------------------------------------------
def test_remote_policy_matches_in_process_and_resets_remotely():
    obs_list = [make_obs(i) for i in range(5)]
    with PolicyServer(make_dummy) as server:
        with RemotePolicy(server.url, expected_chunk_length=8) as pol:
            assert pol.metadata.name == "remote:dummy" and pol.metadata.extra["ulap_server"]
            for seed in (3, 4):
                pol.reset("lift", seed)
                got = [pol.act(o) for o in obs_list]
                want = in_process(obs_list, "lift", seed)
                assert all(np.array_equal(g, w) for g, w in zip(got, want))
            assert not np.array_equal(in_process(obs_list, "lift", 3)[0], got[0])
            st_ = pol.stats
            assert st_["calls"] == 10 and st_["p50_ms"] > 0 and st_["p90_ms"] >= st_["p50_ms"]
            assert st_["mean_ms"] * 10 == pytest.approx(st_["total_ms"])
            pol.reset_stats()
            assert pol.stats["calls"] == 0
        assert server.counts["resets"] == 2 and server.counts["requests"] == 10


def test_remote_policy_metadata_mismatch_is_one_line():
    with PolicyServer(make_dummy) as server:
        with pytest.raises(RemoteMismatchError, match="chunk_length=8, expected 4"):
            RemotePolicy(server.url, expected_chunk_length=4)
        with pytest.raises(RemoteMismatchError, match="action_dim=7, expected 6"):
            RemotePolicy(server.url, expected_action_dim=6)
        with RemotePolicy(server.url, expected_chunk_length=5, truncate_chunk=True) as pol:
            pol.reset("t", 0)
            assert pol.act(make_obs(0)).shape == (5, 7)


def test_concurrent_clients_have_separate_episodes_and_do_not_block():
    obs_list = [make_obs(i) for i in range(6)]
    results, errors = {}, []

    def run(seed):
        try:
            with RemotePolicy(server.url) as pol:
                pol.reset("lift", seed)
                results[seed] = [pol.act(o) for o in obs_list]
        except Exception as exc:   # surfaced below
            errors.append(exc)

    with PolicyServer(make_dummy, max_workers=4) as server:
        slow = RemotePolicy(server.url, call_timeout=10)
        slow.reset("lift", 0)
        t = threading.Thread(target=lambda: slow.act({**obs_list[0], "delay_s": 1.0}))
        t.start()
        time.sleep(0.1)
        start = time.monotonic()
        threads = [threading.Thread(target=run, args=(s,)) for s in (1, 2, 3)]
        [th.start() for th in threads]
        [th.join(20) for th in threads]
        elapsed = time.monotonic() - start
        t.join(10)
        slow.close()
    assert not errors
    assert elapsed < 0.8, f"other clients waited for the slow one ({elapsed:.2f} s)"
    for seed in (1, 2, 3):
        assert all(np.array_equal(g, w) for g, w in zip(results[seed],
                                                          in_process(obs_list, "lift", seed)))


# ---- CLI ----------------------------------------------------------------------------------------
def test_cli_serves_injected_policy_until_stopped(capsys):
    made, urls, stop = [], [], threading.Event()

    def make_policy(name, **kw):
        made.append((name, kw))
        return DummyPolicy(chunk_length=kw.get("chunk_length", 8))

    def on_ready(url):
        urls.append(url)
        with RemotePolicy(url, expected_chunk_length=5) as pol:
            pol.reset("lift", 0)
            assert pol.act(make_obs(0)).shape == (5, 7)
        stop.set()

    rc = cli_main(["--policy", "teacher", "--port", "0", "--chunk-length", "5"],
                  make_policy=make_policy, stop_event=stop, on_ready=on_ready)
    assert rc == 0 and urls and urls[0].startswith("ws://127.0.0.1:")
    assert made[0] == ("teacher", {"chunk_length": 5})
    err = capsys.readouterr().err
    assert urls[0] in err and "stopped" in err


def test_cli_bad_policy_is_one_line_error(capsys):
    def make_policy(name, **kw):
        raise KeyError(f"unknown policy {name!r}")

    assert cli_main(["--policy", "nope", "--port", "0"], make_policy=make_policy) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ulap serve: error:") and "nope" in err and "\n" not in err
    assert cli_main(["--policy", "no.such.module:make", "--port", "0"]) == 2
    assert cli_main(["--policy", "ulap.remote.dummy:make_dummy", "--port", "-5"]) == 2
    assert cli_main(["--port", "0"]) == 2   # --policy missing: argparse usage error


# ---- closed loop: the teacher served remotely gives the in-process episode bit for bit -------
@pytest.mark.slow
def test_remote_teacher_closed_loop_matches_in_process():
    from ulap.control.rollout import PolicyController, run_episode
    from ulap.policies.robosuite_teacher import Teacher
    from ulap.sim.robosuite_env import SimEnv

    env = SimEnv("lift")

    def episode(policy, seed):
        env.reset(seed)
        policy.reset("lift", seed)
        return run_episode(env, PolicyController(policy), max_steps=150, exec_horizon=8)

    with PolicyServer(lambda: Teacher(chunk_length=16)) as server:
        with RemotePolicy(server.url, expected_chunk_length=16) as remote:
            assert remote.metadata.needs_images is False
            for seed in (5, 6):
                local, far = episode(Teacher(chunk_length=16), seed), episode(remote, seed)
                assert (local.success, local.steps, local.schedule) == (far.success, far.steps,
                                                                        far.schedule)
                assert np.array_equal(local.actions, far.actions)
                assert remote.stats["calls"] == far.vla_calls
                remote.reset_stats()
