"""Worker environments: MuJoCo's process-wide asset cache is off wherever a job builds a simulator, and a
model compiled without it equals one compiled from a warm cache."""
import mujoco
import numpy as np
import pytest

from ulap.jobs import cache
from ulap.jobs.envs import env_for, no_asset_cache
from ulap.sim.so101_env import ASSETS_DIR


@pytest.fixture
def asset_cache():
    mj_cache = mujoco.mj_getCache()
    before = mujoco.mj_getCacheCapacity(mj_cache)
    mujoco.mj_setCacheCapacity(mj_cache, 512 << 20)
    yield mj_cache
    cache.clear("env")
    mujoco.mj_setCacheCapacity(mj_cache, before)


def _arrays(model: mujoco.MjModel) -> dict:
    out = {}
    for name in dir(model):
        if not name.startswith("_"):
            value = getattr(model, name)
            if isinstance(value, np.ndarray):
                out[name] = value.copy()
    return out


def test_a_model_compiled_without_the_cache_equals_one_from_a_warm_cache(asset_cache):
    xml = str(ASSETS_DIR / "pick_scene.xml")
    mujoco.MjModel.from_xml_path(xml)
    assert mujoco.mj_getCacheSize(asset_cache) > 0           # the meshes went into the cache
    warm = _arrays(mujoco.MjModel.from_xml_path(xml))
    no_asset_cache()
    assert mujoco.mj_getCacheCapacity(asset_cache) == 0 and mujoco.mj_getCacheSize(asset_cache) == 0
    cold = _arrays(mujoco.MjModel.from_xml_path(xml))
    assert warm.keys() == cold.keys() and len(warm) > 100
    for name in warm:
        np.testing.assert_array_equal(warm[name], cold[name], err_msg=name)


def test_env_for_builds_simulators_without_the_cache(asset_cache):
    env_for("so101", "pick_place", 64)
    assert mujoco.mj_getCacheCapacity(asset_cache) == 0 and mujoco.mj_getCacheSize(asset_cache) == 0
