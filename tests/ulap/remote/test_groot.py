"""GR00T ZeroMQ protocol: wire codecs, GrootPolicy against our GrootServer and against a minimal
server written from the documented protocol (raw msgpack + np.save), faults, closed loop.

Loopback only; every server bound to a random port and stopped at the end of its test.
"""
import io
import json
import threading
import time

import msgpack
import numpy as np
import pytest
import zmq

from ulap.jobs.policies import build_policy
from ulap.remote import groot_wire as gw
from ulap.remote.client import InfrastructureError, RemoteError, RemoteMismatchError, RemotePolicyError
from ulap.remote.dummy import DummyPolicy, make_dummy
from ulap.remote.groot import GrootPolicy, GrootServer, parse_groot_spec

LIBERO = gw.MAPPINGS["libero_panda"]


def make_obs(i=0):
    rng = np.random.default_rng(i)
    return {"agentview_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "eye_in_hand_image": rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            "state": rng.normal(size=8).astype(np.float32), "prompt": "lift the cube",
            "task": "lift", "privileged": {"cube_pos": rng.normal(size=3), "phase": 2, "z": 0.1}}


def in_process(obs_list, task, seed, h=16):
    pol = DummyPolicy(chunk_length=h)
    pol.reset(task, seed)
    return [pol.act(o) for o in obs_list]


def one_line(info):
    text = str(info.value)
    assert text and "\n" not in text and len(text) < 700
    return text


# ---- wire -------------------------------------------------------------------------------------
def _npy(arr):
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


@pytest.mark.parametrize("codec", gw.CODECS)
def test_codec_roundtrip_arrays_scalars_modality_config(codec):
    msg = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.zeros((1, 1, 4, 4, 3), np.uint8),
           "nc": np.arange(20, dtype=np.int16).reshape(4, 5)[:, ::2], "e": np.zeros((0, 7)),
           "s": np.float32(0.25), "i": np.int64(-3), "nested": {"x": [1, "t", None]},
           "mc": gw.ModalityConfig(delta_indices=[0], modality_keys=["image", "wrist_image"])}
    seen = set()
    back = gw.decode(gw.encode(msg, codec), seen)
    assert seen == {codec}
    for k in ("a", "b", "nc", "e"):
        assert back[k].dtype == msg[k].dtype and np.array_equal(back[k], msg[k]) and back[k].flags.writeable
    assert back["s"] == 0.25 and back["i"] == -3 and back["nested"] == {"x": [1, "t", None]}
    assert back["mc"] == msg["mc"]


def test_npy_codec_bytes_are_the_documented_format():
    arr = np.arange(6, dtype="<f4").reshape(2, 3)
    ours = msgpack.unpackb(gw.encode({"x": arr}, gw.NPY), raw=False)
    assert ours == {"x": {"__ndarray_class__": True, "as_npy": _npy(arr)}}
    theirs = msgpack.packb({"x": {"__ndarray_class__": True, "as_npy": _npy(arr)},
                            "mc": {"__ModalityConfig_class__": True,
                                   "as_json": json.dumps({"delta_indices": [0], "modality_keys": ["k"]})}})
    back = gw.decode(theirs)
    assert np.array_equal(back["x"], arr) and back["mc"].modality_keys == ["k"]
    mnp = msgpack.unpackb(gw.encode({"x": arr}, gw.MSGPACK_NUMPY), raw=False)["x"]
    assert mnp == {b"nd": True, b"type": "<f4", b"kind": b"", b"shape": [2, 3], b"data": arr.tobytes()}


@pytest.mark.parametrize("frame, needle", [
    (msgpack.packb({"x": {"__ndarray_class__": True, "as_npy": b"not npy"}}), "not an .npy"),
    (msgpack.packb({"x": {"__ndarray_class__": True, "as_npy": "text"}}), "must be bytes"),
    (msgpack.packb({"x": {b"nd": True, b"type": "|O", b"kind": b"O", b"shape": [1], b"data": b"\0" * 8}}),
     "not allowed"),
    (msgpack.packb({"x": {b"nd": True, b"type": "<f4", b"kind": b"", b"shape": [3], b"data": b"\0" * 8}}),
     "expected 12"),
    (msgpack.packb({"x": {b"nd": True, b"type": "<f4", b"kind": b"V", b"shape": [1], b"data": b"\0" * 4}}),
     "structured"),
    (msgpack.packb({"m": {"__ModalityConfig__": True, "as_json": {"delta_indices": "x"}}}), "delta_indices"),
    (b"\xc1\xc1", "not a valid msgpack"),
])
def test_decode_validates(frame, needle):
    with pytest.raises(gw.GrootWireError, match=needle) as info:
        gw.decode(frame)
    one_line(info)


def test_pickled_npy_is_refused():
    buf = io.BytesIO()
    np.save(buf, np.array([object()], dtype=object), allow_pickle=True)
    with pytest.raises(gw.GrootWireError, match="unreadable") as info:
        gw.decode(msgpack.packb({"x": {"__ndarray_class__": True, "as_npy": buf.getvalue()}}))
    one_line(info)
    with pytest.raises(gw.GrootWireError, match="not allowed"):
        gw.encode({"x": np.array([object()], dtype=object)})


def test_mapping_is_plain_data_and_checked():
    as_dict = json.loads(LIBERO.model_dump_json())
    assert gw.load_mapping(as_dict) == LIBERO
    with pytest.raises(ValueError, match="state: key dims sum to 7, expected state_dim=8") as info:
        gw.load_mapping({**as_dict, "state": ["x:1", "y:1", "z:5"]})
    one_line(info)
    with pytest.raises(ValueError, match="not a built-in"):
        gw.load_mapping("no_such_mapping")
    with pytest.raises(ValueError, match="duplicate"):
        gw.load_mapping({**as_dict, "action": ["x:3", "x:4"]})


def test_mapping_loads_from_toml(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text('primary_video = "front"\nwrist_video = "hand"\nlanguage = "task"\nlayout = "flat"\n'
                    'state = ["eef:6", "grip:2"]\naction = [{key = "delta", dim = 6}, "gripper:1"]\n')
    m = gw.load_mapping(str(path))
    assert m.layout == "flat" and m.video_keys == ["front", "hand"] and m.dims()["action"] == {"delta": 6, "gripper": 1}


# ---- GrootPolicy <-> GrootServer --------------------------------------------------------------
@pytest.mark.parametrize("codec", gw.CODECS)
def test_round_trip_matches_in_process_and_resets_remotely(codec):
    obs_list = [make_obs(i) for i in range(4)]
    with GrootServer(lambda: make_dummy(16), codec=codec) as srv:
        with GrootPolicy(srv.url, expected_chunk_length=16) as pol:
            assert pol.codec == codec   # picked from the server's ModalityConfig tag
            assert pol.metadata.name == "groot:dummy" and pol.metadata.extra["ulap_server"]
            for seed in (3, 4):
                pol.reset("lift", seed)
                got = [pol.act(o) for o in obs_list]
                assert all(np.array_equal(g, w) for g, w in zip(got, in_process(obs_list, "lift", seed)))
                assert got[0].dtype == np.float32 and got[0].shape == (16, 7)
            assert pol.stats["calls"] == 8 and pol.stats["p90_ms"] >= pol.stats["p50_ms"] > 0
        assert srv.counts["resets"] == 2 and srv.counts["actions"] == 8 and srv.counts["errors"] == 0


def test_flat_layout_and_truncation():
    flat = gw.GrootMapping(**{**LIBERO.model_dump(), "layout": "flat", "truncate_chunk": True})
    obs = make_obs(1)
    with GrootServer(lambda: make_dummy(16), mapping=flat) as srv:
        with GrootPolicy(srv.url, mapping=flat, expected_chunk_length=10) as pol:
            pol.reset("lift", 0)
            assert np.array_equal(pol.act(obs), in_process([obs], "lift", 0)[0][:10])
        with pytest.raises(RemoteMismatchError, match="action horizon is 16, expected chunk_length=10"):
            GrootPolicy(srv.url, expected_chunk_length=10)   # default mapping: no truncation


@pytest.mark.parametrize("client, needle", [
    ({"state": ["x:1", "y:1", "z:1", "roll:1", "pitch:1", "yaw:1", "grip:2"]},
     "state key 'grip' is not served"),
    ({"primary_video": "front"}, "video key 'front' is not served"),
    ({"language": "task"}, "language key 'task' is not served"),
    ({"state": ["x:1", "y:1", "z:1", "roll:1", "pitch:1", "yaw:1"], "state_dim": 6},
     r"state keys \['gripper'\] are served but not mapped"),
])
def test_modality_mismatch_is_one_line(client, needle):
    with GrootServer(lambda: make_dummy(16)) as srv:
        mapping = {**LIBERO.model_dump(), **client}
        with pytest.raises(RemoteMismatchError, match=needle) as info:
            GrootPolicy(srv.url, mapping=mapping)
        assert "modality mismatch" in one_line(info)


def test_wrong_dim_is_caught_at_connect_on_our_server():
    server_side = {**LIBERO.model_dump(), "state": ["x:1", "y:1", "z:1", "roll:1", "pitch:1", "yaw:2", "gripper:1"]}
    with GrootServer(lambda: make_dummy(16), mapping=server_side) as srv:
        with pytest.raises(RemoteMismatchError, match="state key 'yaw' has dim 2, the mapping declares 1") as info:
            GrootPolicy(srv.url)
        one_line(info)


class SlowPolicy(DummyPolicy):
    def act(self, observation):
        time.sleep(self.delay)
        return super().act(observation)


def test_timeout_resets_the_socket_and_the_next_call_works():
    slow = SlowPolicy(chunk_length=16)
    slow.delay = 0.0
    with GrootServer(lambda: slow) as srv:
        pol = GrootPolicy(srv.url, expected_chunk_length=16, call_timeout=0.3)
        pol.reset("lift", 0)
        pol.act(make_obs(0))
        slow.delay = 0.8
        start = time.monotonic()
        with pytest.raises(InfrastructureError, match="no reply to get_action within call_timeout=0.3") as info:
            pol.act(make_obs(1))
        one_line(info)
        assert time.monotonic() - start < 2.0 and pol.stats["socket_resets"] == 1
        slow.delay = 0.0
        time.sleep(0.7)   # let the server finish the abandoned request
        pol.reset("lift", 5)   # a fresh REQ socket: not stuck
        assert np.array_equal(pol.act(make_obs(2)), in_process([make_obs(2)], "lift", 5)[0])
        pol.close()


def test_dropped_server_is_infrastructure_error():
    srv = GrootServer(lambda: make_dummy(16)).start()
    pol = GrootPolicy(srv.url, expected_chunk_length=16, connect_timeout=0.3, call_timeout=0.5,
                      retries=2, retry_backoff_s=0.05)
    pol.reset("lift", 1)
    pol.act(make_obs(0))
    srv.stop()
    start = time.monotonic()
    with pytest.raises(InfrastructureError) as info:
        pol.act(make_obs(1))   # mid-episode on a stateful server: never re-sent
    one_line(info)
    assert pol.stats["retries"] == 0
    with pytest.raises(InfrastructureError, match="unreachable.*after 2 retries") as info:
        pol.reset("lift", 2)
    one_line(info)
    assert time.monotonic() - start < 5
    with pytest.raises(InfrastructureError, match="unreachable"):
        GrootPolicy(srv.url, connect_timeout=0.2, retries=0)
    pol.close()


# ---- a minimal GR00T server written from the protocol (raw msgpack + np.save) ----------------
class MiniGroot:
    """ZeroMQ REP server answering get_action with `action(request)`; other endpoints as GR00T's."""

    def __init__(self, action, horizon=16, reset=True):
        self.action, self.horizon, self.has_reset = action, horizon, reset
        self.requests = []
        self._ctx = zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.REP)
        self._sock.setsockopt(zmq.LINGER, 0)
        self.port = self._sock.bind_to_random_port("tcp://127.0.0.1")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)

    @staticmethod
    def decode(obj):
        if "__ndarray_class__" in obj:
            return np.load(io.BytesIO(obj["as_npy"]), allow_pickle=False)
        return obj

    @staticmethod
    def encode(obj):
        if isinstance(obj, np.ndarray):
            return {"__ndarray_class__": True, "as_npy": _npy(obj)}
        return obj

    def _run(self):
        poller = zmq.Poller()
        poller.register(self._sock, zmq.POLLIN)
        while not self._stop.is_set():
            if not poller.poll(50):
                continue
            req = msgpack.unpackb(self._sock.recv(), object_hook=self.decode)
            self.requests.append(req)
            ep = req.get("endpoint")
            if ep == "ping":
                out = {"status": "ok", "message": "Server is running"}
            elif ep == "get_modality_config":
                mc = lambda d, k: {"__ModalityConfig_class__": True, "as_json": {"delta_indices": d, "modality_keys": k}}
                out = {"video": mc([0], ["image", "wrist_image"]),
                       "state": mc([0], ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]),
                       "action": mc(list(range(self.horizon)), ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]),
                       "language": mc([0], ["annotation.human.action.task_description"])}
            elif ep == "reset" and self.has_reset:
                out = {}
            elif ep == "get_action":
                out = self.action(req)
            else:
                out = {"error": f"Unknown endpoint: {ep}"}
            self._sock.send(out if isinstance(out, bytes) else msgpack.packb(out, default=self.encode))
        self._sock.close(linger=0)


def _actions(h=16, dims=(1, 1, 1, 1, 1, 1, 1), keys=("x", "y", "z", "roll", "pitch", "yaw", "gripper"),
             dtype=np.float32):
    return {k: np.full((1, h, d), 0.1 * i, dtype) for i, (k, d) in enumerate(zip(keys, dims))}


def test_policy_talks_to_minimal_server_with_documented_shapes():
    with MiniGroot(lambda req: [_actions(), {}], reset=False) as srv:
        with GrootPolicy(f"tcp://127.0.0.1:{srv.port}", expected_chunk_length=16) as pol:
            assert not pol.metadata.extra["ulap_server"] and pol.codec == gw.NPY
            assert pol.layout == "nested"   # found by the connect-time probe
            pol.reset("lift", 0)   # no reset endpoint on this server: skipped from now on
            pol.reset("lift", 1)
            chunk = pol.act(make_obs(0))
            assert chunk.shape == (16, 7) and np.allclose(chunk[0], 0.1 * np.arange(7))
    resets = [r for r in srv.requests if r["endpoint"] == "reset"]
    assert len(resets) == 1
    probe, act = [r["data"]["observation"] for r in srv.requests if r["endpoint"] == "get_action"]
    assert probe["video"]["image"].shape == (1, 1, 256, 256, 3) and not probe["video"]["image"].any()
    assert probe["language"] == {"annotation.human.action.task_description": [["hold still"]]}
    obs = act
    assert set(obs) == {"video", "state", "language"}   # a GR00T server gets no ulap extension
    assert obs["video"]["image"].shape == (1, 1, 32, 32, 3) and obs["video"]["image"].dtype == np.uint8
    assert obs["state"]["gripper"].shape == (1, 1, 2) and obs["state"]["x"].dtype == np.float32
    assert obs["language"] == {"annotation.human.action.task_description": [["lift the cube"]]}
    assert np.array_equal(np.concatenate([obs["state"][k][0, 0] for k in
                                          ("x", "y", "z", "roll", "pitch", "yaw", "gripper")]),
                          make_obs(0)["state"])


@pytest.mark.parametrize("reply, needle", [
    (lambda r: [_actions(dims=(1, 1, 1, 1, 1, 1, 2)), {}], r"action\['gripper'\]: float32 \(1, 16, 2\), expected \(1, 16, 1\)"),
    (lambda r: [_actions(h=8), {}], r"action\['x'\]: float32 \(1, 8, 1\), expected \(1, 16, 1\)"),
    (lambda r: [{k: v for k, v in _actions().items() if k != "yaw"}, {}], "action key 'yaw' missing"),
    (lambda r: [_actions(dtype=np.int32), {}], "dtype int32, expected float"),
    (lambda r: _actions(), None),   # the older single-dict reply is accepted
])
def test_wrong_shapes_name_the_field(reply, needle):
    with MiniGroot(reply) as srv:
        url = f"tcp://127.0.0.1:{srv.port}"
        if needle is not None:   # the connect-time probe already sees the reply's shapes
            with pytest.raises(RemoteMismatchError, match="connect-time get_action in layout 'nested'.*"
                               + needle) as info:
                GrootPolicy(url, expected_chunk_length=16)
            one_line(info)
        with GrootPolicy(url, expected_chunk_length=16, probe=False) as pol:
            if needle is None:
                assert pol.act(make_obs(0)).shape == (16, 7)
                return
            with pytest.raises(RemoteMismatchError, match=needle) as info:
                pol.act(make_obs(0))
            one_line(info)


@pytest.mark.parametrize("reply, cls, needle", [
    (lambda r: b"\xc1 not msgpack", InfrastructureError, "malformed reply to get_action"),
    (lambda r: "just a string", InfrastructureError, "malformed get_action reply"),
    (lambda r: {"error": "Video key 'image' must be a numpy array\n trace"}, RemoteError, "server error: Video key"),
    (lambda r: b"ERROR", RemoteError, "raw ERROR"),
])
def test_malformed_reply(reply, cls, needle):
    with MiniGroot(reply) as srv:
        with pytest.raises(RemotePolicyError, match=needle) as info:   # with the probe, at connect
            GrootPolicy(f"tcp://127.0.0.1:{srv.port}", expected_chunk_length=16)
        one_line(info)
        with GrootPolicy(f"tcp://127.0.0.1:{srv.port}", expected_chunk_length=16, layout="nested",
                         probe=False) as pol:
            with pytest.raises(cls, match=needle) as info:
                pol.act(make_obs(0))
            one_line(info)
            assert pol.stats["retries"] == 0


def test_server_answers_bad_observations_with_one_line_errors():
    with GrootServer(lambda: make_dummy(16)) as srv:
        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, 5000)
        sock.connect(srv.url)
        good = LIBERO.observation(make_obs(0))
        bad = {**good, "state": {**good["state"], "x": np.zeros((1, 1, 2), np.float32)}}
        for request, needle in (({"endpoint": "get_action", "data": {"observation": bad}},
                                 r"observation.state.x: float32 \(1, 1, 2\), expected float32 \(1, T, 1\)"),
                                ({"endpoint": "nope"}, "Unknown endpoint: nope"),
                                ({"endpoint": "get_action", "data": {"observation": {**good, "video": {}}}},
                                 "observation.video: missing key 'image'")):
            sock.send(gw.encode(request))
            err = gw.decode(sock.recv())["error"]
            assert re_search(needle, err) and "\n" not in err
        sock.send(gw.encode({"endpoint": "ping"}))
        assert gw.decode(sock.recv())["status"] == "ok"   # still serving
        sock.close()


def re_search(pattern, text):
    import re
    return re.search(pattern, text) is not None


def test_api_token():
    with GrootServer(lambda: make_dummy(16), api_token="s3cret") as srv:
        with pytest.raises(RemoteError, match="Unauthorized"):
            GrootPolicy(srv.url)
        with GrootPolicy(srv.url, api_token="s3cret") as pol:
            assert pol.metadata.chunk_length == 16


def test_specs():
    assert parse_groot_spec("groot:tcp://h:5555") == ("tcp://h:5555", {})
    assert parse_groot_spec("groot:tcp://h:5555?mapping=libero_panda&codec=npy&timeout=2.5") == \
        ("tcp://h:5555", {"mapping": "libero_panda", "codec": "npy", "call_timeout": 2.5})
    assert parse_groot_spec("groot:tcp://h:1?layout=n1.5&probe=0") == \
        ("tcp://h:1", {"layout": "n1.5", "probe": False})
    for bad, needle in (("?x=1", "unknown option 'x'"), ("?layout=n16", r"layout='n16', expected one of auto, nested"),
                        ("?probe=yes", "probe='yes', expected 0 or 1"), ("?layout", "not key=value pairs")):
        with pytest.raises(ValueError, match=needle) as info:
            parse_groot_spec("groot:tcp://h:1" + bad)
        one_line(info)
    with pytest.raises(ValueError, match="did you mean 'teacher'"):
        build_policy("served-groot:teachr", 16)
    with GrootServer(lambda: make_dummy(16)) as srv:
        pol = build_policy("groot:" + srv.url, 16)
        assert isinstance(pol, GrootPolicy) and pol.metadata.chunk_length == 16
        pol.close()


# ---- closed loop: the teacher served over GR00T gives the in-process rows ----------------------
@pytest.mark.slow
def test_served_groot_teacher_matches_in_process():
    from ulap.jobs.evaluate import Condition, evaluate_episode
    from ulap.sim.initial_states import make_initial_states

    rec = make_initial_states("lift", "eval", 1, 5)[0]
    rec["state"] = [float(x) for x in rec["state"]]
    base = {"init": rec, "camera_size": 64, "chunk_length": 16, "stride": 4, "train_dir": "", "backend": "torch",
            "threads": 1, "task_index": 0, "save_episode": False}
    for cond in (Condition("vla_only", "vla_only", "vla_only", 16),
                 Condition("latency_vla_only_k3", "latency_vla_only", "vla_only", 8, "", 0, 3)):
        local = evaluate_episode(dict(base, condition=cond.to_dict(), policy="teacher"))["row"]
        remote = evaluate_episode(dict(base, condition=cond.to_dict(), policy="served-groot:teacher"))["row"]
        assert remote == local and local["steps"] > 0
