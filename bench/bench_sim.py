"""Simulator benchmark: per-camera render time at 128² and 224² with
robosuite's default vs our fast settings, per-control-step physics time, and episodes/minute of
recorded teacher episodes with 1 and 2 worker processes, all in one run.

Goals: <= 15 ms per 128² camera frame, >= 1.8x throughput from 1 to 2 workers.
Usage: .venv/bin/python bench/bench_sim.py [--episodes 16] [--task lift] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MUJOCO_GL", "egl")

CAMS = ("agentview", "robot0_eye_in_hand")


def _median_ms(fn, n: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1000)


def bench_render(task: str, n: int) -> list[dict]:
    from ulap.sim.robosuite_env import SimEnv
    from ulap.sim.render import RenderSettings
    rows = []
    for size in (128, 224):
        for name, settings in (("default", RenderSettings.default()), ("fast", RenderSettings.fast())):
            env = SimEnv(task, size, render=settings)
            env.reset(0)
            for cam in CAMS:
                rows.append({"what": f"render {cam}", "size": size, "settings": name,
                             "ms": _median_ms(lambda: env.render(cam), n)})
            env.close()
    return rows


def bench_physics(task: str, n: int) -> list[dict]:
    import robosuite
    import robosuite.macros as macros

    from ulap.sim.robosuite_env import PhysicsSettings, SimEnv
    from ulap.sim.robosuite_tasks import task_spec
    rows = []
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.3, 0.3, (n, 7))
    macros.SIMULATION_TIMESTEP = 0.002  # robosuite's own env.step at its default timestep
    rs = robosuite.make(task_spec(task).env_name, robots="Panda", has_renderer=False, has_offscreen_renderer=False,
                        use_camera_obs=False, control_freq=20, horizon=10**9, ignore_done=True, hard_reset=False)
    rs.reset()
    it = iter(acts)
    rows.append({"what": "robosuite env.step (timestep 0.002)", "ms": _median_ms(lambda: rs.step(next(it, acts[0])), n - 1)})
    rs.close()
    for ts in (0.002, 0.005):
        env = SimEnv(task, 128, physics=PhysicsSettings(timestep=ts))
        env.reset(0)
        it = iter(acts)
        rows.append({"what": f"SimEnv.step (timestep {ts})", "ms": _median_ms(lambda: env.step(next(it, acts[0])), n - 1)})
        env.close()
    return rows


_ENVS: dict = {}


def _episode(item: tuple) -> tuple[float, bool, int]:
    """One recorded teacher episode (collect-like: 224², frames every 4 steps, MCAP encoding)."""
    from ulap.control.rollout import PolicyController, run_episode
    from ulap.io.episodes import episode_bytes
    from ulap.policies.robosuite_teacher import Teacher
    from ulap.sim.robosuite_env import SimEnv
    task, seed, size = item
    t = time.perf_counter()
    env = _ENVS.get((task, size))
    if env is None:
        env = _ENVS[(task, size)] = SimEnv(task, size)
    env.reset(seed)
    pol = Teacher(16)
    pol.reset(task, seed)
    res = run_episode(env, PolicyController(pol), max_steps=env.spec.max_steps, exec_horizon=16, record_stride=4)
    episode_bytes(res.to_dict())
    return time.perf_counter() - t, res.success, res.steps


def bench_workers(task: str, episodes: int, size: int) -> list[dict]:
    rows, ctx = [], mp.get_context("spawn")
    items = [(task, 1000 + i, size) for i in range(episodes)]
    for workers in (1, 2):
        with ctx.Pool(workers) as pool:
            pool.map(_episode, [(task, 1, size)] * workers)  # env construction and imports outside the timing
            t = time.perf_counter()
            out = pool.map(_episode, items, chunksize=1)
            wall = time.perf_counter() - t
        rows.append({"what": f"episodes/min ({workers} worker{'s' if workers > 1 else ''})", "workers": workers,
                     "episodes_per_min": episodes / wall * 60, "mean_episode_s": float(np.mean([o[0] for o in out])),
                     "successes": int(sum(o[1] for o in out)), "mean_steps": float(np.mean([o[2] for o in out]))})
    rows.append({"what": "speedup 1 -> 2 workers", "ratio": rows[1]["episodes_per_min"] / rows[0]["episodes_per_min"]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="lift")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--size", type=int, default=224, help="camera size of the episode benchmark")
    ap.add_argument("--json", help="also write the rows as JSON here")
    a = ap.parse_args(argv)
    load = os.getloadavg()[0]
    print(f"# bench_sim: task {a.task}, {os.cpu_count()} cpus, load average {load:.2f} at start "
          "(other processes on the machine skew the 2-worker speedup)")
    rows = bench_render(a.task, a.repeats) + bench_physics(a.task, a.repeats * 3) + \
        bench_workers(a.task, a.episodes, a.size)
    print(f"{'measurement':46s} {'value':>12s}")
    for r in rows:
        if "size" in r:
            print(f"{r['what'] + ' ' + str(r['size']) + '² ' + r['settings']:46s} {r['ms']:9.1f} ms")
        elif "ms" in r:
            print(f"{r['what']:46s} {r['ms']:9.2f} ms")
        elif "episodes_per_min" in r:
            print(f"{r['what']:46s} {r['episodes_per_min']:9.1f} /min  (mean {r['mean_episode_s']:.2f} s/episode, "
                  f"{r['successes']} successes, {r['mean_steps']:.0f} steps)")
        else:
            print(f"{r['what']:46s} {r['ratio']:9.2f} x")
    print(f"# load average {os.getloadavg()[0]:.2f} at the end")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
