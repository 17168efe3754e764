"""GR00T observation layouts: GrootPolicy against loopback servers of the three Isaac-GR00T server
kinds users run, written here from NVIDIA's published wire format (raw msgpack; msgpack-numpy maps
for N1.6, np.save payloads for N1.5), not from ulap's codec:

- "n1.6":     gr00t/policy/server_client.py `PolicyServer` around `Gr00tPolicy` (nested observation,
              handler(**data), reset endpoint, [action, info] replies);
- "n1.6-sim": the same server around `Gr00tSimPolicyWrapper` (`--use-sim-policy-wrapper`, NVIDIA's
              LIBERO evaluation): flat "video.k" / "state.k" keys, answers "action.k";
- "n1.5":     gr00t/eval/service.py: get_action's data is the flat observation itself, prefixed
              modality keys, no reset endpoint, the action map alone as the reply.

Each layout is found at connect (or the connect fails in one line naming the fix), and drives a
closed-loop rollout whose rows equal the in-process reference policy's; our GrootServer serves
each layout too, and the teacher served in each layout gives the in-process evaluation rows.
Loopback only; every server bound to a random port and stopped at the end of its test.
"""
import hashlib
import io
import json
import threading

import msgpack
import numpy as np
import pytest
import zmq

from ulap.io.observation import IMAGE, PROMPT, STATE, WRIST_IMAGE
from ulap.jobs.policies import build_policy
from ulap.remote import groot_wire as gw
from ulap.remote.client import RemoteError, RemoteMismatchError
from ulap.remote.dummy import DummyPolicy, make_dummy
from ulap.remote.groot import GrootPolicy, GrootServer

H = 16
VIDEO = ("image", "wrist_image")
STATE_KEYS = (("x", 1), ("y", 1), ("z", 1), ("roll", 1), ("pitch", 1), ("yaw", 1), ("gripper", 2))
ACTION_KEYS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
LANG = "annotation.human.action.task_description"
PROMPT_TEXT = "put the bowl on the plate"


def one_line(info):
    text = str(info.value)
    assert text and "\n" not in text and len(text) < 700
    return text


# ---- the in-process reference policy (stateless, so any server kind can hold it) -------------
def reference_chunk(image, wrist, state, prompt):
    digest = hashlib.sha256(np.ascontiguousarray(image).tobytes() + np.ascontiguousarray(wrist).tobytes()
                            + prompt.encode()).digest()
    rng = np.random.default_rng(int.from_bytes(digest[:8], "little"))
    chunk = rng.uniform(-0.5, 0.5, (H, 7)).astype(np.float32)
    state = np.asarray(state, np.float32)
    chunk[:, :6] += np.float32(0.1) * np.tanh(state[:6])
    chunk[:, 6] += np.float32(0.1) * np.tanh(state[6] + state[7])
    return chunk


def rollout(act, steps=5, execute=4):
    """An evaluation-style closed loop: each chunk's first `execute` actions move the state and
    the scene; a row per decision (step, chunk bytes, state bytes)."""
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (48, 48, 3), dtype=np.uint8)
    state = np.zeros(8, np.float32)
    rows = []
    for step in range(steps):
        chunk = act({IMAGE: image, WRIST_IMAGE: wrist, STATE: state, PROMPT: PROMPT_TEXT})
        assert chunk.shape == (H, 7) and chunk.dtype == np.float32
        for a in chunk[:execute]:
            state = (state + np.float32(0.05) * np.concatenate([a[:6], a[6:], -a[6:]])).astype(np.float32)
            image = np.roll(image, 1, axis=0)
        rows.append((step, chunk.tobytes(), state.tobytes()))
    return rows


def in_process_rows():
    return rollout(lambda o: reference_chunk(o[IMAGE], o[WRIST_IMAGE], o[STATE], o[PROMPT]))


# ---- NVIDIA-style servers, from the published wire format ------------------------------------
def _npy(arr):
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _decode(obj):
    if "__ndarray_class__" in obj:   # N1.5 MsgSerializer
        return np.load(io.BytesIO(obj["as_npy"]), allow_pickle=False)
    if b"nd" in obj:                 # msgpack-numpy (N1.6)
        if not obj[b"nd"]:
            return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"type"]))[0]
        return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"type"])).reshape(obj[b"shape"])
    return obj


class NvidiaStyleServer:
    """ZeroMQ REP server answering like an Isaac-GR00T server of `kind` around the reference policy."""

    def __init__(self, kind, fail=None):
        assert kind in ("n1.6", "n1.6-sim", "n1.5")
        self.kind, self.fail = kind, fail
        self.requests = []
        self._sock = zmq.Context.instance().socket(zmq.REP)
        self._sock.setsockopt(zmq.LINGER, 0)
        self.port = self._sock.bind_to_random_port("tcp://127.0.0.1")
        self.url = f"tcp://127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(5)

    def encode(self, obj):
        if isinstance(obj, np.ndarray):
            if self.kind == "n1.5":
                return {"__ndarray_class__": True, "as_npy": _npy(obj)}
            return {b"nd": True, b"type": obj.dtype.str, b"kind": b"", b"shape": list(obj.shape),
                    b"data": obj.tobytes()}
        return obj

    def modality_config(self):
        n15 = self.kind == "n1.5"

        def mc(delta, keys, prefix):
            keys = [f"{prefix}.{k}" if n15 and prefix else k for k in keys]
            body = {"delta_indices": delta, "modality_keys": keys}
            if n15:   # N1.5: ModalityConfig.model_dump_json()
                return {"__ModalityConfig_class__": True, "as_json": json.dumps(body)}
            return {"__ModalityConfig__": True, "as_json": body}

        return {"video": mc([0], VIDEO, "video"), "state": mc([0], [k for k, _ in STATE_KEYS], "state"),
                "action": mc(list(range(H)), ACTION_KEYS, "action"), "language": mc([0], [LANG], None)}

    # the policy side: each kind reads the observation the way its NVIDIA class does
    def get_action(self, data):
        if self.fail:
            raise RuntimeError(self.fail)
        if self.kind == "n1.5":   # RobotInferenceServer: policy.get_action(data)
            obs = data
            batched = obs["state.x"].ndim == 3
            img, wrist = (obs[f"video.{k}"][0, -1] if batched else obs[f"video.{k}"][-1] for k in VIDEO)
            state = np.concatenate([obs[f"state.{k}"][0, -1] if batched else obs[f"state.{k}"][-1]
                                    for k, _ in STATE_KEYS])
            prompt = obs[LANG][0]
        else:   # PolicyServer: handler(**data) with handler = get_action(observation, options=None)
            extra = sorted(set(data) - {"observation", "options"})
            if extra:
                raise TypeError(f"get_action() got an unexpected keyword argument '{extra[0]}'")
            if "observation" not in data:
                raise TypeError("get_action() missing 1 required positional argument: 'observation'")
            obs = data["observation"]
            if self.kind == "n1.6-sim":   # Gr00tSimPolicyWrapper: flat keys -> nested
                nested = {"video": {k: obs[f"video.{k}"] for k in VIDEO},
                          "state": {k: obs[f"state.{k}"] for k, _ in STATE_KEYS},
                          "language": {LANG: [[str(s)] for s in obs[LANG]]}}
            else:
                nested = obs
            for modality in ("video", "state", "language"):   # Gr00tPolicy.check_observation
                if not isinstance(nested.get(modality), dict):
                    raise AssertionError(f"Observation must contain a '{modality}' key")
            for k in VIDEO:
                v = nested["video"][k]
                if v.dtype != np.uint8 or v.ndim != 5 or v.shape[1] != 1 or v.shape[-1] != 3:
                    raise AssertionError(f"Video key '{k}' must be (B, T, H, W, 3) uint8, got {v.shape}")
            for k, d in STATE_KEYS:
                v = nested["state"][k]
                if v.dtype != np.float32 or v.ndim != 3 or v.shape[1:] != (1, d):
                    raise AssertionError(f"State key '{k}' must be (B, 1, {d}) float32, got {v.shape}")
            img, wrist = (nested["video"][k][0, -1] for k in VIDEO)
            state = np.concatenate([nested["state"][k][0, -1] for k, _ in STATE_KEYS])
            prompt = nested["language"][LANG][0][0]
            batched = True
        chunk = reference_chunk(img, wrist, state, prompt)
        action = {}
        for i, k in enumerate(ACTION_KEYS):
            part = np.ascontiguousarray(chunk[:, i:i + 1])
            action[k if self.kind == "n1.6" else f"action.{k}"] = part[None] if batched else part
        return action if self.kind == "n1.5" else [action, {}]

    def _run(self):
        poller = zmq.Poller()
        poller.register(self._sock, zmq.POLLIN)
        while not self._stop.is_set():
            if not poller.poll(50):
                continue
            req = msgpack.unpackb(self._sock.recv(), object_hook=_decode, raw=False)
            self.requests.append(req)
            ep = req.get("endpoint", "get_action")
            try:
                if ep == "ping":
                    out = {"status": "ok", "message": "Server is running"}
                elif ep == "get_modality_config":
                    out = self.modality_config()
                elif ep == "reset" and self.kind != "n1.5":
                    out = {}
                elif ep == "get_action":
                    out = self.get_action(req.get("data", {}))
                else:
                    raise ValueError(f"Unknown endpoint: {ep}")
            except KeyError as exc:   # str(KeyError) is the quoted key, as the servers answer it
                out = {"error": str(exc)}
            except Exception as exc:
                out = {"error": str(exc)}
            self._sock.send(msgpack.packb(out, default=self.encode, use_bin_type=True))
        self._sock.close(linger=0)

    def calls(self, endpoint):
        return [r for r in self.requests if r.get("endpoint") == endpoint]


KINDS = [("n1.6", "nested", gw.MSGPACK_NUMPY, 1), ("n1.6-sim", "flat", gw.MSGPACK_NUMPY, 2),
         ("n1.5", "n1.5", gw.NPY, 0)]


@pytest.mark.parametrize("kind, layout, codec, probes", KINDS)
def test_each_server_kind_is_found_at_connect_and_drives_a_closed_loop_like_in_process(kind, layout, codec,
                                                                                        probes):
    with NvidiaStyleServer(kind) as srv:
        with GrootPolicy(srv.url, expected_chunk_length=H) as pol:
            assert pol.layout == layout and pol.codec == codec and pol.metadata.extra["layout"] == layout
            assert len(srv.calls("get_action")) == probes   # blank-frame probes: nested first, then flat
            pol.reset("libero_spatial_0", 0)
            rows = rollout(pol.act)
        assert rows == in_process_rows()
    sent = srv.calls("get_action")[-1]["data"]
    assert len(srv.calls("reset")) == (0 if kind == "n1.5" else 1)   # N1.5 has no reset: never sent
    if kind == "n1.5":   # data is the flat observation, unbatched as NVIDIA's N1.5 clients send it
        assert "observation" not in sent and sent["video.image"].shape == (1, 64, 64, 3)
        assert sent["state.gripper"].shape == (1, 2) and sent[LANG] == [PROMPT_TEXT]
    elif kind == "n1.6-sim":
        obs = sent["observation"]
        assert obs["video.wrist_image"].shape == (1, 1, 48, 48, 3) and obs["state.x"].shape == (1, 1, 1)
        assert obs[LANG] == [PROMPT_TEXT] and "video" not in obs
    else:
        assert set(sent["observation"]) == {"video", "state", "language"}


@pytest.mark.parametrize("kind, how, needle", [
    ("n1.6-sim", {"layout": "nested"},
     r"layout 'nested' failed \(server error: 'video.image'\); the server takes layout 'flat': set layout=flat"),
    ("n1.6", {"mapping": "libero_panda_sim"},
     r"layout 'flat' failed \(server error: Observation must contain a 'video' key\); "
     r"the server takes layout 'nested': set layout=nested"),
    ("n1.6", {"layout": "n1.5"}, r"carry no modality prefix \('image'\).*set layout=nested or layout=flat"),
    ("n1.5", {"layout": "nested"}, r"carry modality prefixes \('video.image'\).*N1.5.*set layout=n1.5"),
    ("n1.5", {"mapping": "libero_panda_sim"}, r"layout 'flat' was asked for.*set layout=n1.5"),
])
def test_a_wrong_layout_fails_at_connect_naming_the_fix(kind, how, needle):
    with NvidiaStyleServer(kind) as srv:
        with pytest.raises(RemoteMismatchError, match="layout mismatch: .*" + needle) as info:
            GrootPolicy(srv.url, expected_chunk_length=H, **how)
        one_line(info)
        query = "&".join(f"{k}={v}" for k, v in how.items())
        with pytest.raises(RemoteMismatchError, match=needle):   # the same through a policy spec
            build_policy(f"groot:{srv.url}?{query}", H)


def test_the_named_layout_mappings_connect_without_guessing():
    for kind, name in (("n1.6", "libero_panda_nested"), ("n1.6-sim", "libero_panda_sim"),
                       ("n1.5", "libero_panda_n15")):
        with NvidiaStyleServer(kind) as srv:
            with GrootPolicy(srv.url, mapping=name, expected_chunk_length=H) as pol:
                assert pol.layout == gw.MAPPINGS[name].layout
            assert len(srv.calls("get_action")) == (0 if kind == "n1.5" else 1)   # one probe confirms it


def test_without_the_probe_the_sim_wrapper_fails_at_the_first_get_action():
    with NvidiaStyleServer("n1.6-sim") as srv:
        with build_policy(f"groot:{srv.url}?probe=0", H) as pol:   # trusts "nested" for auto
            assert pol.layout == "nested" and not srv.calls("get_action")
            with pytest.raises(RemoteError, match=r"server error: 'video.image'") as info:
                pol.act({IMAGE: np.zeros((8, 8, 3), np.uint8), WRIST_IMAGE: np.zeros((8, 8, 3), np.uint8),
                         STATE: np.zeros(8, np.float32), PROMPT: "x"})
            one_line(info)
        with build_policy(f"groot:{srv.url}?probe=0&layout=flat", H) as pol:
            assert rollout(pol.act, steps=2) == in_process_rows()[:2]


def test_no_working_layout_names_both_attempts():
    with NvidiaStyleServer("n1.6", fail="CUDA out of memory") as srv:
        with pytest.raises(RemoteMismatchError, match=r"no observation layout works \(nested: server error: "
                           r"CUDA out of memory; flat: server error: CUDA out of memory\)") as info:
            GrootPolicy(srv.url, expected_chunk_length=H)
        one_line(info)


def test_layout_mappings_are_plain_data_and_checked():
    assert {n: m.layout for n, m in gw.MAPPINGS.items()} == {
        "libero_panda": "auto", "libero_panda_nested": "nested", "libero_panda_sim": "flat",
        "libero_panda_n15": "n1.5"}
    base = json.loads(gw.MAPPINGS["libero_panda"].model_dump_json())
    for bad, needle in (({"layout": "n16"}, "layout: Input should be 'auto', 'nested', 'flat' or 'n1.5'"),
                        ({"probe_image_size": [0, 4]}, "probe_image_size: .* expected two sizes >= 1")):
        with pytest.raises(ValueError, match=needle) as info:
            gw.load_mapping({**base, **bad})
        one_line(info)
    with pytest.raises(ValueError, match="GrootPolicy: layout 'n16'"):
        GrootPolicy("tcp://127.0.0.1:1", layout="n16")
    with pytest.raises(ValueError, match="GrootServer: layout 'n16'"):
        GrootServer(lambda: make_dummy(H), layout="n16")


# ---- our GrootServer in each layout ---------------------------------------------------------
def _obs(i):
    rng = np.random.default_rng(i)
    return {IMAGE: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            WRIST_IMAGE: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8),
            STATE: rng.normal(size=8).astype(np.float32), PROMPT: "lift the cube", "task": "lift",
            "privileged": {"cube_pos": rng.normal(size=3)}}


@pytest.mark.parametrize("layout", gw.LAYOUTS)
def test_our_server_serves_each_layout_like_in_process(layout):
    obs_list = [_obs(i) for i in range(3)]
    with GrootServer(lambda: make_dummy(H), layout=layout) as srv:
        with GrootPolicy(srv.url, expected_chunk_length=H) as pol:
            assert pol.layout == layout   # announced in our ping extension: no probe
            for seed in (3, 4):
                pol.reset("lift", seed)
                ref = DummyPolicy(chunk_length=H)
                ref.reset("lift", seed)
                assert all(np.array_equal(pol.act(o), ref.act(o)) for o in obs_list)
        # N1.5 has no reset endpoint: our client starts the episode with its first observation
        assert srv.counts["resets"] == 2 and srv.counts["actions"] == 6 and srv.counts["errors"] == 0


def test_our_n15_server_answers_an_n15_client_request():
    with GrootServer(lambda: make_dummy(H), layout="n1.5") as srv:
        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVTIMEO, 5000)
        sock.connect(srv.url)

        def call(request):
            sock.send(msgpack.packb(request, default=lambda a: {"__ndarray_class__": True, "as_npy": _npy(a)}))
            return msgpack.unpackb(sock.recv(), object_hook=_decode, raw=False)

        mc = call({"endpoint": "get_modality_config"})
        assert json.loads(mc["video"]["as_json"])["modality_keys"] == ["video.image", "video.wrist_image"]
        assert json.loads(mc["action"]["as_json"])["modality_keys"][0] == "action.x"
        assert call({"endpoint": "reset", "data": {"options": None}})["error"].endswith("Unknown endpoint: reset")
        o = _obs(0)
        obs = {"video.image": o[IMAGE][None], "video.wrist_image": o[WRIST_IMAGE][None], LANG: [o[PROMPT]]}
        i = 0
        for k, d in STATE_KEYS:   # float64, as NVIDIA's N1.5 LIBERO client builds them
            obs[f"state.{k}"] = o[STATE][i:i + d].astype(np.float64)[None]
            i += d
        action = call({"endpoint": "get_action", "data": obs})
        assert sorted(action) == sorted(f"action.{k}" for k in ACTION_KEYS)
        assert action["action.x"].shape == (H, 1) and action["action.x"].dtype == np.float32
        ref = DummyPolicy(chunk_length=H)
        ref.reset(o[PROMPT], 0)   # no reset, no task: (prompt, default seed)
        want = ref.act({**{k: o[k] for k in (IMAGE, WRIST_IMAGE, PROMPT)},
                        STATE: o[STATE].astype(np.float64).astype(np.float32)})
        assert np.array_equal(np.concatenate([action[f"action.{k}"] for k in ACTION_KEYS], axis=1), want)
        bad = {**obs, "state.x": np.zeros((1, 3))}
        err = call({"endpoint": "get_action", "data": bad})["error"]
        assert err.endswith("observation['state.x']: float64 (1, 3), expected float (T, 1)")
        del obs["video.image"]
        err = call({"endpoint": "get_action", "data": obs})["error"]
        assert "observation: missing key 'video.image' (layout 'n1.5' sends flat keys" in err
        sock.close()


def test_served_groot_options():
    with pytest.raises(ValueError, match=r"served-groot:teacher: layout='n16', expected one of nested, flat, "
                       r"n1.5") as info:
        build_policy("served-groot:teacher?layout=n16", H)
    one_line(info)
    with pytest.raises(ValueError, match="unknown option 'x'"):
        build_policy("served-groot:teacher?layout=flat&x=1", H)


# ---- closed loop: the teacher served in each layout gives the in-process evaluation rows ------
@pytest.mark.slow
@pytest.mark.parametrize("layout", gw.LAYOUTS)
def test_served_groot_teacher_in_each_layout_matches_in_process(layout):
    from ulap.jobs.evaluate import Condition, evaluate_episode
    from ulap.sim.initial_states import make_initial_states

    rec = make_initial_states("lift", "eval", 1, 5)[0]
    rec["state"] = [float(x) for x in rec["state"]]
    base = {"init": rec, "camera_size": 64, "chunk_length": 16, "stride": 4, "train_dir": "", "backend": "torch",
            "threads": 1, "task_index": 0, "save_episode": False,
            "condition": Condition("vla_only", "vla_only", "vla_only", 16).to_dict()}
    local = evaluate_episode(dict(base, policy="teacher"))["row"]
    remote = evaluate_episode(dict(base, policy=f"served-groot:teacher?layout={layout}"))["row"]
    assert remote == local and local["steps"] > 0
