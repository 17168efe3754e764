"""Environments as worker jobs see them: one env per (benchmark, task, camera size, disturbances) per
process, its task, action layout and episode metadata, and the initial-state records it starts from
(ulap/sim: robosuite's SimEnv without disturbances, every other case the backend's BenchmarkEnv)."""
from __future__ import annotations

import mujoco

from ulap.jobs.cache import cached
from ulap.sim.benchmark import DEFAULT_PLACEMENT, BenchmarkEnv
from ulap.sim.disturbances import Disturbances
from ulap.sim.initial_states import make_initial_states, make_record, record_benchmark, reset_to_record
from ulap.sim.registry import get_benchmark, make_env
from ulap.sim.robosuite_env import SimEnv

__all__ = ["DEFAULT_PLACEMENT", "ROBOSUITE", "action_dim", "action_layout", "benchmark_metadata", "disturbances_of",
           "env_for", "initial_states_job", "make_record", "no_asset_cache", "record_benchmark", "reset_to_record", "task_info"]

ROBOSUITE = "robosuite"


def no_asset_cache() -> None:
    """Switch off MuJoCo's process-wide asset cache: the compiler keeps every decoded mesh and texture it
    loaded (up to 512 MiB; a robosuite scene's ~93 MB, MetaWorld's ~38) for the process's life, while a
    worker holds one simulator at a time. Compiling without it gives the same model; a robosuite scene
    then compiles in ~2.4 s instead of ~1.3 s (measured here)."""
    cache = mujoco.mj_getCache()
    if mujoco.mj_getCacheCapacity(cache):
        mujoco.mj_setCacheCapacity(cache, 0)
        mujoco.mj_clearCache(cache)


def initial_states_job(item: dict) -> list[dict]:
    """The initial-state records of one task's set (item: benchmark, task, set, count, seed, placement),
    states as float lists: the audit draws them in workers, so the long-lived main process never builds
    a simulator."""
    no_asset_cache()
    records = make_initial_states(item["benchmark"], item["task"], item["set"], item["count"], item["seed"],
                                  item["placement"])
    for r in records:
        r["state"] = [float(x) for x in r["state"]]
    return records


def disturbances_of(spec) -> Disturbances | None:
    """An item's `disturbances` (None, a Disturbances, or its manifest mapping) as settings; None when
    nothing is switched on (paper §4.5, ulap/sim/disturbances.py)."""
    d = spec if isinstance(spec, Disturbances) or spec is None else Disturbances.from_dict(spec)
    return d if d is not None and d.enabled else None


def env_for(benchmark: str, task: str, camera_size: int, disturbances=None) -> SimEnv | BenchmarkEnv:
    """One env per (benchmark, task, camera size, disturbances) per process: GL contexts are never
    freed mid-run. robosuite without disturbances is SimEnv (the robosuite-only path, unchanged);
    anything else is ulap.sim.registry.make_env."""
    dist = disturbances_of(disturbances)
    key = (benchmark, task, int(camera_size), dist)   # Disturbances is a frozen (hashable) dataclass
    no_asset_cache()
    if benchmark == ROBOSUITE and dist is None:
        return cached("env", key, lambda: SimEnv(task, camera_size=camera_size))
    return cached("env", key, lambda: make_env(benchmark, task, int(camera_size), disturbances=dist))


def action_layout(benchmark: str, task: str):
    """The ActionLayout of a benchmark's task (for stages that build no env themselves, e.g. the
    replay: ulap.analysis.offline.trajectories.trajectory(..., layout=)), without building a simulator."""
    return get_benchmark(benchmark).action_layout(task)


def action_dim(env) -> int:
    """The env's action width (robosuite's 7 when no env is given)."""
    return 7 if env is None else int(env.action.dim)


def task_info(env) -> tuple[str, str, int]:
    """(task id, instruction, step limit) of a SimEnv or BenchmarkEnv."""
    if isinstance(env, SimEnv):
        return env.spec.id, env.spec.instruction, env.spec.max_steps
    return env.task.id, env.task.instruction, env.task.max_steps


def benchmark_metadata(env) -> dict:
    """Episode metadata of a BenchmarkEnv: benchmark, control rate (MCAP log times), action/state
    widths, and the seeded disturbances with what they did (paper §4.5). A robosuite SimEnv's
    episodes keep their metadata as it was (20 Hz, 7 / 8 are the MCAP defaults)."""
    if isinstance(env, SimEnv):
        return {}
    meta = {"benchmark": env.benchmark, "control_freq": float(env.control_hz),
            "action_dim": int(env.action.dim), "state_dim": int(env.state_dim)}
    if env.disturbances is not None:
        meta["disturbances"] = env.disturbances.to_dict()
        meta["disturbance_events"] = env.disturbance_events
    return meta
