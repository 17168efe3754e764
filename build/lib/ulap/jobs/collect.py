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

from ulap.control.interleaving import nudged_teacher_check, record_seeds
from ulap.control.rollout import PolicyController, run_episode
from ulap.io.episodes import episode_bytes
from ulap.jobs.envs import DEFAULT_PLACEMENT, ROBOSUITE, benchmark_metadata, env_for, make_record, task_info
from ulap.jobs.policies import INFRA_RETRIES, InfrastructureError, build_policy
from ulap.predictor.device import torch_threads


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
