"""Episode runner semantics (exec horizon, history, recording; the latency model: test_latency.py) and MCAP episode files."""
import numpy as np
import pytest

from ulap.control.rollout import run_episode
from ulap.io.episodes import episode_bytes, read_episode
from ulap.io.observation import IMAGE, PROMPT, STATE, TASK, WRIST_IMAGE


class FakeEnv:
    """1-D integrator: state = step count; succeeds once the summed x action reaches `goal`."""

    def __init__(self, goal=None, size=8):
        self.t, self.pos, self.goal, self.size, self.executed = 0, 0.0, goal, size, []

    def get_state(self):
        return np.array([self.t, self.pos], dtype=np.float64)

    def observe(self, images):
        obs = {STATE: np.full(8, self.t, np.float32), TASK: "fake", PROMPT: "do it"}
        if images:
            rng = np.random.default_rng(self.t)
            obs[IMAGE] = rng.integers(0, 256, (self.size, self.size, 3), dtype=np.uint8)
            obs[WRIST_IMAGE] = rng.integers(0, 256, (self.size, self.size, 3), dtype=np.uint8)
        return obs

    def step(self, action):
        self.t += 1
        self.pos += float(action[1])
        self.executed.append(np.array(action))

    def success(self):
        return self.goal is not None and self.pos >= self.goal - 1e-9


class Script:
    """Decision d returns rows [100 d + j, 1, 0, 0, 0, 0, grip] with the scripted source."""

    def __init__(self, sources, length=6, grip=0.5, images=False):
        self.sources, self.length, self.grip, self.images = sources, length, grip, images
        self.calls = []

    def needs_images(self, decision):
        return self.images

    def planned_source(self, decision):
        return self.sources[decision % len(self.sources)]

    def decide(self, decision, obs, history):
        self.calls.append((decision, int(obs[STATE][0]), history.copy(), IMAGE in obs))
        chunk = np.zeros((self.length, 7), np.float32)
        chunk[:, 0] = 100 * decision + np.arange(self.length)
        chunk[:, 1] = 1.0
        chunk[:, 6] = self.grip
        return chunk, self.sources[decision % len(self.sources)]


def write_episode(path, episode, **kwargs):
    path.write_bytes(episode_bytes(episode, **kwargs))
    return path


def test_exec_horizon_and_history():
    env, ctl = FakeEnv(), Script("VL")
    r = run_episode(env, ctl, max_steps=10, exec_horizon=4)
    assert r.steps == 10 and r.decisions == 3 and r.schedule == "VLV" and (r.vla_calls, r.local_calls) == (2, 1)
    assert r.actions[:, 0].tolist() == [0, 1, 2, 3, 100, 101, 102, 103, 200, 201]
    assert "".join(r.sources) == "VVVVLLLLVV" and r.boundaries.tolist() == [0, 4, 8]
    assert [c[1] for c in ctl.calls] == [0, 4, 8]  # decided on the boundary observation
    assert not ctl.calls[0][2].any()  # zeros before the start
    np.testing.assert_array_equal(ctl.calls[1][2][:, 0], [0, 1, 2, 3])  # last H executed, any branch
    np.testing.assert_array_equal(ctl.calls[2][2][:, 0], [100, 101, 102, 103])
    assert not r.success and r.frames == [] and r.states is None


# latency-aware execution (paper §4.5): tests/ulap/control/test_latency.py


def test_stops_at_success_mid_chunk():
    r = run_episode(FakeEnv(goal=5), Script("V"), max_steps=50, exec_horizon=4)
    assert r.success and r.steps == 5 and r.decisions == 2 and len(r.actions) == 5


def test_recording_stride_and_boundaries():
    events = []
    env = FakeEnv()
    r = run_episode(env, Script("VL"), max_steps=10, exec_horizon=4, record_stride=3, recorder=events.append)
    assert [f["step"] for f in r.frames] == [0, 3, 4, 6, 8, 9]  # every 3 steps and every boundary
    assert r.states.shape == (11, 8) and r.states[:, 0].tolist() == list(range(11))
    assert [c["source"] for c in r.chunks] == ["V", "L", "V"] and r.chunks[1]["chunk"].shape == (6, 7)
    assert [e["kind"] for e in events].count("chunk") == 3 and [e["kind"] for e in events].count("frame") == 6
    assert np.array_equal(r.frames[2][IMAGE], env_image(4))


def env_image(t):
    e = FakeEnv()
    e.t = t
    return e.observe(True)[IMAGE]


def test_images_only_when_needed():
    ctl = Script("V", images=False)
    run_episode(FakeEnv(), ctl, max_steps=8, exec_horizon=4)
    assert not any(c[3] for c in ctl.calls)
    ctl = Script("V", images=True)
    run_episode(FakeEnv(), ctl, max_steps=8, exec_horizon=4)
    assert all(c[3] for c in ctl.calls)


@pytest.mark.parametrize("kwargs,match", [
    ({"exec_horizon": 8}, r"chunk of shape \(6, 7\), expected \[>= 8, 7\]"),
    ({"vla_delay_steps": 4}, "must be < exec_horizon"),
    ({"vla_delay_steps": -1}, "vla_delay_steps must be an integer >= 0"),
    ({"record_stride": 0}, "record_stride must be an integer >= 1"),
    ({"max_steps": 0}, "max_steps must be an integer >= 1"),
])
def test_runner_bad_inputs(kwargs, match):
    args = {"max_steps": 10, "exec_horizon": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        run_episode(FakeEnv(), Script("V"), **args)


def test_runner_bad_source():
    with pytest.raises(ValueError, match="source 'X'"):
        run_episode(FakeEnv(), Script("X"), max_steps=4, exec_horizon=4)


# ---- MCAP files -------------------------------------------------------------------------------
def _record(**kw):
    r = run_episode(FakeEnv(goal=9, size=16), Script("VVL"), max_steps=20, exec_horizon=4, vla_delay_steps=1,
                    record_stride=4)
    d = r.to_dict()
    d["metadata"] = {"task": "fake", "split": "train", "init_id": "fake/train/0000", "seed": 7, "policy": "teacher",
                     **kw}
    return r, d


def test_mcap_roundtrip(tmp_path):
    r, d = _record()
    path = write_episode(tmp_path / "ep.mcap", d)
    e = read_episode(path)
    assert np.array_equal(e["actions"], r.actions) and e["sources"] == "".join(r.sources)
    assert np.array_equal(e["states"], r.states) and e["state_steps"].tolist() == list(range(r.steps + 1))
    assert e["frame_steps"].tolist() == [f["step"] for f in r.frames]
    for key in (IMAGE, WRIST_IMAGE):
        assert np.array_equal(e[key], np.stack([f[key] for f in r.frames]))  # PNG is lossless
    assert e["chunk_sources"] == r.schedule and e["chunk_steps"].tolist() == r.issued.tolist()
    assert all(np.array_equal(a, c["chunk"]) for a, c in zip(e["chunks"], r.chunks))
    assert np.array_equal(e["initial_state"], r.initial_state) and e["initial_state"].dtype == np.float64
    m = e["metadata"]
    assert m["task"] == "fake" and m["seed"] == 7 and m["success"] is True and m["steps"] == r.steps
    assert m["schedule"] == r.schedule and m["init_id"] == "fake/train/0000"


def test_mcap_byte_identical_and_readable_by_mcap(tmp_path):
    from mcap.reader import make_reader
    _, d1 = _record()
    _, d2 = _record()
    a = write_episode(tmp_path / "a.mcap", d1).read_bytes()
    b = write_episode(tmp_path / "b.mcap", d2).read_bytes()
    assert a == b
    with open(tmp_path / "a.mcap", "rb") as f:
        topics = {c.topic for _, c, _ in make_reader(f).iter_messages()}
    assert {"/camera/agentview", "/camera/eye_in_hand", "/state", "/action", "/chunk", "/initial_state"} <= topics
    _, d3 = _record(seed_note="different")
    assert episode_bytes(d3) != a


def test_mcap_jpeg_option(tmp_path):
    r, d = _record()
    e = read_episode(write_episode(tmp_path / "j.mcap", d, image_format="jpeg"))
    assert e["metadata"]["image_format"] == "jpeg" and e[IMAGE].shape == (len(r.frames), 16, 16, 3)
    with pytest.raises(ValueError, match="image format must be 'png' or 'jpeg'"):
        episode_bytes(d, image_format="bmp")


@pytest.mark.parametrize("cut", [0.5, 0.9, 0.999])
def test_truncated_file_is_one_line_error(tmp_path, cut):
    _, d = _record()
    data = episode_bytes(d)
    p = tmp_path / "trunc.mcap"
    p.write_bytes(data[: int(len(data) * cut)])
    with pytest.raises(ValueError, match=r"trunc\.mcap: .*(truncated|corrupt)") as ei:
        read_episode(p)
    assert "\n" not in str(ei.value)


def test_corrupt_and_missing_files(tmp_path):
    _, d = _record()
    data = bytearray(episode_bytes(d))
    data[len(data) // 2] ^= 0xFF  # inside the zstd chunk: CRC / decompression fails
    p = tmp_path / "flip.mcap"
    p.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"flip\.mcap: corrupt episode file"):
        read_episode(p)
    with pytest.raises(ValueError, match=r"nope\.mcap: cannot read"):
        read_episode(tmp_path / "nope.mcap")


@pytest.mark.slow
def test_real_episode_roundtrip(tmp_path):
    from ulap.control.rollout import PolicyController
    from ulap.policies.robosuite_teacher import Teacher
    from ulap.sim.robosuite_env import SimEnv
    env = SimEnv("lift", 64)
    env.reset(1000)
    pol = Teacher(16)
    pol.reset("lift", 1000)
    r = run_episode(env, PolicyController(pol), max_steps=120, exec_horizon=16, record_stride=4)
    env.close()
    d = r.to_dict()
    d["metadata"] = {"task": "lift", "seed": 1000}
    e = read_episode(write_episode(tmp_path / "lift.mcap", d))
    assert r.success and np.array_equal(e[IMAGE], np.stack([f[IMAGE] for f in r.frames]))
    assert e[IMAGE].std() > 10 and np.array_equal(e["actions"], r.actions)
