"""Named sets of initial conditions, rebuilding them exactly, and the train/eval overlap audit
(paper App. B, VLA-JEPA: "no overlap with evaluation initial states,
L-infinity tolerance 1e-4").

Records, for every backend of ulap/sim/benchmark.py: {task, split, index, seed, base_seed, id,
state}, where `state` is the backend's audit vector (BenchmarkEnv.init_vector) and `reset(seed,
placement)` rebuilds the initial state exactly. The seed is hashed from the record's identity
(benchmark, task, split, placement, index, base seed), never from the order of generation.
- robosuite (the embedded default; records byte-identical to the robosuite-only pipeline): the
  state is the flattened MuJoCo state right after reset, and the record adds what rebuilds the
  scene exactly: the model XML's sha256, the scene seed and the physics settings. It has no
  `benchmark` / `placement` fields; readers take "robosuite" / "id".
- other backends: the record adds `benchmark` and `placement`; `state` is e.g. MetaWorld's accepted
  random vector (object and goal positions) or SO-101's [block x, y, goal x, y].
"""
from __future__ import annotations

import hashlib
import re

import numpy as np

from ulap.sim.benchmark import DEFAULT_PLACEMENT, BenchmarkEnv, closest_error
from ulap.sim.registry import benchmark_names, get_benchmark
from ulap.sim.registry import make_env as make_benchmark_env
from ulap.sim.robosuite_env import PhysicsSettings, SimEnv
from ulap.sim.robosuite_tasks import task_spec

ROBOSUITE = "robosuite"
_SPLIT = re.compile(r"^[A-Za-z0-9_.-]+$")


def derive_seed(task: str, split: str, index: int, base_seed: int, benchmark: str = ROBOSUITE,
                placement: str = DEFAULT_PLACEMENT) -> int:
    """Seed of one initial state from its identity (31-bit, valid for every numpy seeding API);
    robosuite's default placement keeps the robosuite-only key (its seeds are unchanged)."""
    if benchmark == ROBOSUITE and placement == DEFAULT_PLACEMENT:
        key = f"ulap-init/{task}/{split}/{int(index)}/{int(base_seed)}"
    else:
        key = f"ulap-init/{benchmark}/{task}/{split}/{placement}/{int(index)}/{int(base_seed)}"
    return int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little") % 2**31


def record_id(task: str, split: str, index: int, placement: str = DEFAULT_PLACEMENT) -> str:
    """`task/split/0007`; a non-default placement set is named in the split part (`eval@ood`)."""
    part = split if placement == DEFAULT_PLACEMENT else f"{split}@{placement}"
    return f"{task}/{part}/{int(index):04d}"


def record_benchmark(record: dict) -> str:
    return str(record.get("benchmark", ROBOSUITE))


def record_placement(record: dict) -> str:
    return str(record.get("placement", DEFAULT_PLACEMENT))


def _check(benchmark: str, task: str, split, count, base_seed, placement: str = DEFAULT_PLACEMENT) -> None:
    if benchmark == ROBOSUITE:
        task_spec(task)
    else:
        get_benchmark(benchmark).task(task)
    places = get_benchmark(benchmark).placements
    if placement not in places:
        raise closest_error(f"{benchmark} placement", placement, places)
    if not isinstance(split, str) or not _SPLIT.match(split):
        raise ValueError(f"initial states: split must be a non-empty name such as 'train' or 'eval', got {split!r}")
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"initial states: count must be a positive integer, got {count!r}")
    if isinstance(base_seed, bool) or not isinstance(base_seed, (int, np.integer)):
        raise ValueError(f"initial states: base_seed must be an integer, got {base_seed!r}")


def make_initial_states(benchmark: str, task, set_name=None, count=None, base_seed: int = 0,
                        placement: str = DEFAULT_PLACEMENT, *, physics: PhysicsSettings = PhysicsSettings(),
                        env=None) -> list[dict]:
    """`count` records of `benchmark`'s `task`, set `set_name` (e.g. "train", "eval"), drawn from
    `placement`; record i depends only on (benchmark, task, set_name, placement, i, base_seed).

    The robosuite-only form make_initial_states(task, split, count, base_seed=0) (its first argument
    not a benchmark name) is still accepted: it is the robosuite benchmark with placement "id"."""
    if benchmark not in benchmark_names():   # make_initial_states(task, split, count[, base_seed])
        if isinstance(set_name, str):        # the benchmark form with a misspelt benchmark
            raise closest_error("benchmark", benchmark, benchmark_names())
        legacy_seed = base_seed if count is None else count
        benchmark, task, set_name, count, base_seed = ROBOSUITE, benchmark, task, set_name, legacy_seed
    _check(benchmark, task, set_name, count, base_seed, placement)
    own = env is None
    if own:
        env = (SimEnv(task, camera_size=64, physics=physics) if benchmark == ROBOSUITE
               else make_benchmark_env(benchmark, task, camera_size=64))
    have = env.spec.id if isinstance(env, SimEnv) else env.task.id
    if have != task or getattr(env, "benchmark", ROBOSUITE) != benchmark:
        raise ValueError(f"initial states: env is for {getattr(env, 'benchmark', ROBOSUITE)} task {have!r}, "
                         f"not {benchmark} task {task!r}")
    try:
        return [make_record(env, set_name, i, base_seed, placement) for i in range(int(count))]
    finally:
        if own:
            env.close()


def make_record(env, split: str, index: int, base_seed: int, placement: str = DEFAULT_PLACEMENT) -> dict:
    """Reset `env` (a SimEnv or any BenchmarkEnv) to initial state `index` of `split` drawn from
    `placement`, and describe it (what rebuilds it exactly)."""
    if isinstance(env, SimEnv) or env.benchmark == ROBOSUITE:
        if placement != DEFAULT_PLACEMENT:
            raise closest_error("robosuite placement", placement, (DEFAULT_PLACEMENT,))
        sim = env if isinstance(env, SimEnv) else env.sim   # RobosuiteEnv wraps a SimEnv
        seed = derive_seed(sim.spec.id, split, index, base_seed)
        env.reset(seed)
        return {"id": record_id(sim.spec.id, split, index), "task": sim.spec.id, "split": split,
                "index": int(index), "seed": seed, "base_seed": int(base_seed), "state": sim.get_state(),
                "model_sha256": sim.model_sha256, "scene_seed": sim.scene_seed,
                "physics": {"timestep": sim.physics.timestep, "control_freq": sim.physics.control_freq}}
    task = env.task.id
    seed = derive_seed(task, split, index, base_seed, env.benchmark, placement)
    env.reset(seed, placement)
    return {"id": record_id(task, split, index, placement), "task": task, "split": split, "index": int(index),
            "seed": seed, "base_seed": int(base_seed), "benchmark": env.benchmark, "placement": placement,
            "state": np.asarray(env.init_vector(), dtype=np.float64)}


def reset_to_record(env, record: dict) -> None:
    """Reset `env` to `record`'s initial state and check that the backend's state vector (robosuite
    SimEnv: the flattened MuJoCo state; a BenchmarkEnv: its init_vector) reproduces the record's
    `state` bit for bit; a mismatch is a one-line ValueError."""
    seed = int(record["seed"])
    if isinstance(env, SimEnv):
        env.reset(seed)
        got = env.get_state()
    else:
        env.reset(seed, record_placement(record))
        got = env.init_vector()
    want = np.asarray(record["state"], dtype=np.float64)
    if want.shape != got.shape or not np.array_equal(got, want):
        raise ValueError(f"initial state {record.get('id', '?')}: reset does not reproduce the recorded state")


def select(records: list[dict], task: str, split: str) -> list[dict]:
    """The records of one task and split; a missing set is a one-line ValueError."""
    out = [r for r in records if r.get("task") == task and r.get("split") == split]
    if not out:
        have = sorted({f"{r.get('task')}/{r.get('split')}" for r in records})
        raise ValueError(f"initial states: no set {task}/{split}; available: {', '.join(have) or 'none'}")
    return out


def env_from_record(record: dict, camera_size: int = 224, **env_kwargs) -> tuple[SimEnv | BenchmarkEnv, dict]:
    """Rebuild the scene of `record` and reset to it; returns (env, first observation with images).

    robosuite: the model hash and the reset state are checked against the record (bit for bit);
    other backends: make_env(benchmark, task) and the reset's init_vector against `state`."""
    if record_benchmark(record) != ROBOSUITE:
        for key in ("task", "seed", "state"):
            if key not in record:
                raise ValueError(f"initial state record {record.get('id', '?')}: missing field {key!r}")
        env = make_benchmark_env(record_benchmark(record), record["task"], camera_size, **env_kwargs)
        try:
            reset_to_record(env, record)
        except ValueError:
            env.close()
            raise
        return env, env.observe(images=True)
    for key in ("task", "seed", "state", "model_sha256"):
        if key not in record:
            raise ValueError(f"initial state record {record.get('id', '?')}: missing field {key!r}")
    phys = record.get("physics") or {}
    physics = PhysicsSettings(timestep=float(phys.get("timestep", PhysicsSettings.timestep)),
                              control_freq=int(phys.get("control_freq", PhysicsSettings.control_freq)))
    env = SimEnv(record["task"], camera_size, physics=physics, scene_seed=record.get("scene_seed"), **env_kwargs)
    if env.model_sha256 != record["model_sha256"]:
        env.close()
        raise ValueError(f"initial state {record.get('id', '?')}: model sha256 {env.model_sha256[:12]} "
                         f"differs from the record's {str(record['model_sha256'])[:12]} (robosuite version?)")
    env.reset(int(record["seed"]))
    state = np.asarray(record["state"], dtype=np.float64)
    if state.shape != env.get_state().shape or not np.array_equal(state, env.get_state()):
        env.close()
        raise ValueError(f"initial state {record.get('id', '?')}: reset does not reproduce the recorded state")
    return env, env.observe(images=True)


def audit_disjoint(train_records: list[dict], eval_records: list[dict], tol: float = 1e-4,
                   nearest: int = 3) -> dict:
    """Per task, L-infinity distances between every train and every eval initial state.

    Returns {"tol", "ok", "tasks": {task: {"train", "eval", "min_distance", "nearest": [...]}},
    "violations": [{"task", "train_id", "eval_id", "distance"}]}; a pair within `tol` is a violation.
    """
    if not np.isfinite(tol) or tol < 0:
        raise ValueError(f"audit: tol must be a non-negative number, got {tol!r}")
    report = {"tol": float(tol), "tasks": {}, "violations": []}
    tasks = sorted({r["task"] for r in train_records} | {r["task"] for r in eval_records})
    for task in tasks:
        tr = [r for r in train_records if r["task"] == task]
        ev = [r for r in eval_records if r["task"] == task]
        entry = {"train": len(tr), "eval": len(ev), "min_distance": None, "nearest": []}
        report["tasks"][task] = entry
        if not tr or not ev:
            continue
        a = _stack(tr, task, "train")
        b = _stack(ev, task, "eval")
        if a.shape[1] != b.shape[1]:
            raise ValueError(f"audit: {task} train states have {a.shape[1]} values, eval states {b.shape[1]}")
        dist = np.stack([np.max(np.abs(a - row), axis=1) for row in b], axis=1)  # [train, eval]
        order = np.argsort(dist, axis=None, kind="stable")
        entry["min_distance"] = float(dist.flat[order[0]])
        for k in order[:nearest]:
            i, j = np.unravel_index(k, dist.shape)
            entry["nearest"].append({"train_id": tr[i]["id"], "eval_id": ev[j]["id"], "distance": float(dist[i, j])})
        for i, j in zip(*np.nonzero(dist <= tol)):
            report["violations"].append({"task": task, "train_id": tr[i]["id"], "eval_id": ev[j]["id"],
                                         "distance": float(dist[i, j])})
    report["ok"] = not report["violations"]
    return report


def _stack(records: list[dict], task: str, which: str) -> np.ndarray:
    try:
        return np.stack([np.asarray(r["state"], dtype=np.float64).ravel() for r in records])
    except (KeyError, ValueError) as e:
        raise ValueError(f"audit: {task} {which} states are missing or of unequal length ({e})") from None
