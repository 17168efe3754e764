"""Teacher rollouts for the `collect` stage: one episode per item, plain data in and out.

Items carry only identity and settings (benchmark, task, split, placement, index, seeds, sizes,
disturbances), so the result does not depend on which worker runs it or in what order.

Benchmarks (ulap/sim/benchmark.py): an item's `benchmark` (default "robosuite") picks the
simulator. robosuite runs ulap.sim.robosuite_env.SimEnv exactly as the robosuite-only pipeline did (its
episodes and records are byte-identical); every other backend, and robosuite with seeded
disturbances, runs the backend's BenchmarkEnv. The in-process `teacher` is the benchmark's chunked
privileged teacher bound to the env (ulap/policies/benchmark_teachers.py make_teacher; robosuite:
the unbound scripted Teacher, as before); `served:`, `remote:` and GR00T policies are unchanged.
"""
from __future__ import annotations

from ulap.control.rollout import PolicyController, run_episode
from ulap.io.episodes import episode_bytes
from ulap.jobs.cache import cached
from ulap.jobs.encode import encoder_for
from ulap.learned.policy import LearnedBasePolicy
from ulap.learned.train import load_base
from ulap.predictor.device import torch_threads
from ulap.policies.base import Policy
from ulap.policies.benchmark_teachers import make_teacher
from ulap.control.interleaving import nudged_teacher_check, record_seeds
from ulap.policies.registry import make_policy
from ulap.remote.client import InfrastructureError, RemotePolicy
from ulap.remote.groot import build_groot_policy
from ulap.remote.server import PolicyServer
from ulap.sim.benchmark import DEFAULT_PLACEMENT, BenchmarkEnv
from ulap.sim.registry import make_env
from ulap.sim.disturbances import Disturbances
from ulap.sim.robosuite_env import SimEnv
from ulap.sim.initial_states import make_record

INFRA_RETRIES = 3  # the paper counts only valid trials after infrastructure failures (§4, App. real robot)
ROBOSUITE = "robosuite"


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
    if benchmark == ROBOSUITE and dist is None:
        return cached("env", key, lambda: SimEnv(task, camera_size=camera_size))
    return cached("env", key, lambda: make_env(benchmark, task, int(camera_size), disturbances=dist))


def learned_base(directory: str, chunk_length: int, env) -> LearnedBasePolicy:
    """The `base` stage's learned base policy (ulap/learned), its checkpoint and frozen encoder loaded once
    per process; bound to the env's action layout."""
    ckpt = cached("learned_base", directory, lambda: load_base(directory))
    encoder = encoder_for(ckpt.encoder, ckpt.grid, ckpt.backend, ckpt.theia_path)
    return LearnedBasePolicy(ckpt, encoder, chunk_length, env.action)


def build_policy(spec: str, chunk_length: int, env=None) -> Policy:
    """`teacher` (in process; bound to `env` for non-robosuite benchmarks), `learned:DIR` (the `base`
    stage's learned base in DIR, in process), `remote:ws://HOST:PORT` (an openpi websocket server), or
    `served:NAME` (NAME served on loopback by a background server thread of this process, spoken to
    over the wire)."""
    if spec.startswith("learned:"):
        return learned_base(spec.removeprefix("learned:"), chunk_length, env)
    if spec.startswith(("groot:", "served-groot:")):  # GR00T ZeroMQ servers (ulap/remote/groot.py)
        return build_groot_policy(spec, chunk_length)
    if spec.startswith("served:"):
        name = spec.removeprefix("served:")
        make_policy(name, chunk_length=chunk_length)  # unknown name: one-line error before serving
        server = cached("policy_server", (name, chunk_length),
                        lambda: PolicyServer(lambda: make_policy(name, chunk_length=chunk_length)).start())
        spec = "remote:" + server.url
    if spec.startswith("remote:"):
        return RemotePolicy(spec.removeprefix("remote:"), expected_chunk_length=chunk_length,
                            expected_action_dim=action_dim(env))
    if spec == "teacher" and env is not None and env.benchmark != ROBOSUITE:
        return make_teacher(env, chunk_length)   # the benchmark's chunked teacher, bound to the env
    return make_policy(spec, chunk_length=chunk_length)


def action_layout(benchmark: str, task: str):
    """The ActionLayout of a benchmark's task (for stages that build no env themselves, e.g. the
    replay: ulap.analysis.offline.trajectories.trajectory(..., layout=))."""
    return env_for(benchmark, task, 64).action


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


def collect_episode(item: dict) -> dict:
    """One rollout at one torch thread (a learned base's numbers do not depend on the worker), the
    process's thread count restored after."""
    with torch_threads(1):
        return _collect_episode(item)


def _collect_episode(item: dict) -> dict:
    """Roll out the base policy from one train initial state; returns the CSV row, MCAP bytes, record."""
    task, H = item["task"], int(item["chunk_length"])
    bench, placement = item.get("benchmark", ROBOSUITE), item.get("placement", DEFAULT_PLACEMENT)
    env = env_for(bench, task, item["camera_size"], item.get("disturbances"))
    _, instruction, max_steps = task_info(env)
    policy = build_policy(item["policy"], H, env)
    retries = 0
    while True:
        record = make_record(env, item["split"], int(item["index"]), int(item["base_seed"]), placement)
        policy.reset(task, record["seed"])
        try:
            result = run_episode(env, PolicyController(policy), max_steps=max_steps,
                                 exec_horizon=int(item.get("exec_horizon", H)), history_length=H,
                                 record_stride=int(item["stride"]))
            break
        except InfrastructureError:  # a dropped server is re-run; task failures are results
            if retries >= INFRA_RETRIES:
                raise
            retries += 1
    episode = result.to_dict()
    episode["metadata"] = {"task": task, "split": item["split"], "init_id": record["id"], "seed": record["seed"],
                           "policy": policy.metadata.name, "chunk_length": H,
                           "exec_horizon": int(item.get("exec_horizon", H)), "stride": int(item["stride"]),
                           "instruction": instruction, "camera_size": int(item["camera_size"]),
                           **benchmark_metadata(env)}
    row = {"task": task, "split": item["split"], "init_id": record["id"], "index": int(item["index"]),
           "seed": record["seed"], "success": int(result.success), "steps": result.steps,
           "decisions": result.decisions, "policy_calls": result.vla_calls, "frames": len(result.frames),
           "infra_retries": retries}
    data = episode_bytes(episode, image_format=item.get("image_format", "jpeg"))
    return {"row": row, "mcap": data, "record": record}


def interleaving_job(item: dict) -> dict:
    """The nudged-teacher interleaving check (ulap/control/interleaving.py) of one task on its chain's
    first `states` train initial states: successes of VLA-only and of rho 0.5 / 0.75 with the teacher's own
    chunk, nudged, on the local decisions."""
    seeds = record_seeds(item["benchmark"], item["task"], item["split"], item["states"], item["base_seed"],
                         item["placement"])
    check = nudged_teacher_check(item["benchmark"], item["task"], seeds, item["chunk_length"],
                                 item["exec_horizon"], item.get("disturbances"), placement=item["placement"])
    return {"task": item["task"], "episodes": check.episodes, "successes": dict(check.successes),
            "passed": check.passed()}
