"""ulap/learned/policy.py: the learned base behind the Policy interface reads only what a VLA receives
(IMAGE, WRIST_IMAGE, STATE, TASK; never PRIVILEGED), returns bounded chunks with a binarized gripper,
and its executed prefix does not depend on how many actions are requested."""
import numpy as np
import pytest

from ulap.io.observation import IMAGE, PRIVILEGED, STATE, TASK, WRIST_IMAGE
from ulap.learned.config import BaseError
from ulap.learned.policy import LearnedBasePolicy
from ulap.learned.train import load_base
from ulap.policies.base import PolicyMetadata

from .support import CHUNK, LAYOUT, FakeEncoder, make_obs

pytestmark = pytest.mark.slow
ALLOWED = {IMAGE, WRIST_IMAGE, STATE, TASK}


class RecordingObservation(dict):
    """An observation that records every key read; enumerating it records "*all*"."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.read = set()

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)

    def __contains__(self, key):
        self.read.add(key)
        return super().__contains__(key)

    def get(self, key, default=None):
        self.read.add(key)
        return super().get(key, default)

    def keys(self):
        self.read.add("*all*")
        return super().keys()

    def items(self):
        self.read.add("*all*")
        return super().items()

    def values(self):
        self.read.add("*all*")
        return super().values()

    def __iter__(self):
        self.read.add("*all*")
        return super().__iter__()


@pytest.fixture(params=["mlp", "act"])
def base(request):
    return load_base(request.getfixturevalue(f"{request.param}_checkpoint")[0])


def policy(base, chunk_length=16, encoder=None):
    return LearnedBasePolicy(base, encoder or FakeEncoder(), chunk_length, LAYOUT)


def test_act_reads_only_the_vla_inputs(base):
    p = policy(base)
    p.reset("lift", 0)
    obs = RecordingObservation(make_obs(0), extra_key=np.ones(3), **{"observation/state": np.zeros(8)})
    assert PRIVILEGED in obs
    obs.read.clear()
    chunk = p.act(obs)
    assert chunk.shape == (16, 7)
    assert obs.read and obs.read <= ALLOWED, obs.read
    assert PRIVILEGED not in obs.read
    # and the chunk does not depend on the privileged entry or on the extra keys
    plain = {k: v for k, v in make_obs(0).items() if k in ALLOWED}
    assert np.array_equal(_act(base, plain), chunk)


def _act(base, obs, chunk_length=16, task="lift"):
    p = policy(base, chunk_length)
    p.reset(task, 0)
    return p.act(obs)


def test_chunk_shape_bounds_and_binary_gripper(base):
    enc = FakeEncoder()
    p = policy(base, 20, enc)
    assert isinstance(p.metadata, PolicyMetadata) and p.metadata.chunk_length == 20 and p.metadata.action_dim == 7
    assert p.metadata.needs_images and p.metadata.extra["generated"] == CHUNK
    p.reset("stack", 3)
    for i in range(3):
        c = p.act(make_obs(i, task="stack"))
        assert c.shape == (20, 7) and c.dtype == np.float32 and np.all(np.isfinite(c))
        assert np.all(c >= np.asarray(LAYOUT.low)) and np.all(c <= np.asarray(LAYOUT.high))
        assert set(np.unique(c[:, 6])) <= {LAYOUT.low[6], LAYOUT.high[6]}
    assert enc.calls == 3           # both views go through the frozen encoder once per call


def test_full_chunk_length_is_accepted_longer_is_not(base):
    assert policy(base, CHUNK).metadata.chunk_length == CHUNK
    for bad in (CHUNK + 1, 0, 2.0, True):
        with pytest.raises(BaseError, match=f"outside \\[1, {CHUNK}\\]") as e:
            policy(base, bad)
        assert "\n" not in str(e.value)


def test_reset_and_observation_errors(base):
    p = policy(base)
    with pytest.raises(RuntimeError, match="reset"):
        p.act(make_obs(0))
    with pytest.raises(BaseError, match="task 'door' not trained on"):
        p.reset("door", 0)
    p.reset("lift", 0)
    with pytest.raises(BaseError, match="lacks"):
        p.act({k: v for k, v in make_obs(0).items() if k != WRIST_IMAGE})
    with pytest.raises(BaseError, match="episode reset for 'lift'"):
        p.act(make_obs(0, task="stack"))
    # an openpi client sends no task: the episode's reset task is used
    assert np.array_equal(p.act({k: v for k, v in make_obs(0).items() if k != TASK}), p.act(make_obs(0)))


def test_prefix_does_not_depend_on_the_requested_length(base):
    obs = make_obs(4)
    long = _act(base, obs, CHUNK)
    for k in (1, 8, 30):
        assert np.array_equal(_act(base, obs, k), long[:k])


def test_different_views_give_different_chunks(base):
    assert not np.array_equal(_act(base, make_obs(0), CHUNK), _act(base, make_obs(1), CHUNK))
