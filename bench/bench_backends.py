"""Benchmark backends (ulap/sim/benchmark.py): render ms per 224² view, control steps per second
(no rendering), and chunked open-loop teacher success with decisions per episode.

Goal: <= 20 ms per 224² MetaWorld view. Teacher episodes execute every action of each H-step
chunk open loop (paper §3) and stop at success or the task's step limit.
Usage: .venv/bin/python bench/bench_backends.py [--seeds 2] [--first-seed 0] [--metaworld all|mt10|TASK,...]
       [--so101-episodes 20] [--backends robosuite,metaworld,so101] [--disturbances JSON] [--skip-perf]
       [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MUJOCO_GL", "egl")

from ulap.io.observation import IMAGE, WRIST_IMAGE
from ulap.policies.benchmark_teachers import make_teacher
from ulap.sim.registry import get_benchmark
from ulap.sim.disturbances import Disturbances

REPRESENTATIVE = {"robosuite": "lift", "metaworld": "pick-place-v3", "so101": "pick_place"}


def _median_ms(fn, n: int) -> float:
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1000)


def bench_render_and_steps(bench: str, n_frames: int, n_steps: int) -> dict:
    env = get_benchmark(bench).make_env(REPRESENTATIVE[bench], 224)
    env.reset(0)
    out = {"backend": bench, "task": env.task.id,
           **{f"render_ms_{v}": _median_ms(lambda v=v: env.render(v), n_frames) for v in (IMAGE, WRIST_IMAGE)}}
    rng = np.random.default_rng(0)
    acts = rng.uniform(np.asarray(env.action.low) * 0.3, np.asarray(env.action.high) * 0.3, (n_steps, env.action.dim))
    t = time.perf_counter()
    for a in acts:
        env.step(a)
    out["steps_per_s"] = n_steps / (time.perf_counter() - t)
    out["control_hz"] = env.control_hz
    env.close()
    return out


def teacher_episode(env, seed: int, H: int, placement: str = "id") -> dict:
    env.reset(seed, placement)
    teacher = make_teacher(env, H)
    teacher.reset(env.task.id, seed)
    decisions = 0
    while env.steps < env.max_steps and not env.success():
        chunk = teacher.act(env.observe(images=False))
        decisions += 1
        for a in chunk:
            env.step(a)
            if env.success() or env.steps >= env.max_steps:
                break
    return {"success": bool(env.success()), "steps": env.steps, "decisions": decisions}


def bench_teacher(bench: str, tasks: list[str], seeds: list[int], H: int, placements=("id",),
                  disturbances: Disturbances | None = None) -> list[dict]:
    rows = []
    b = get_benchmark(bench)
    for task in tasks:
        env = b.make_env(task, 64, disturbances=disturbances)
        for placement in placements:
            t = time.perf_counter()
            eps = [teacher_episode(env, s, H, placement) for s in seeds]
            rows.append({"backend": bench, "task": task, "suite": env.task.suite, "placement": placement,
                         "episodes": len(eps), "successes": sum(e["success"] for e in eps),
                         "mean_steps": float(np.mean([e["steps"] for e in eps])),
                         "min_decisions": min(e["decisions"] for e in eps),
                         "mean_decisions": float(np.mean([e["decisions"] for e in eps])),
                         "seconds": time.perf_counter() - t})
            print(f"  {bench} {task} [{placement}]: {rows[-1]['successes']}/{len(eps)}, "
                  f"{rows[-1]['mean_steps']:.0f} steps, {rows[-1]['mean_decisions']:.1f} decisions", flush=True)
        env.close()
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", default="robosuite,metaworld,so101")
    ap.add_argument("--seeds", type=int, default=2, help="teacher episodes per task (robosuite, MetaWorld)")
    ap.add_argument("--first-seed", type=int, default=0, help="episode seeds are first-seed, first-seed + 1, ...")
    ap.add_argument("--metaworld", default="mt10", help="all, mt10, a suite name, or comma-separated task ids")
    ap.add_argument("--so101-episodes", type=int, default=20, help="per placement set (id, ood)")
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--disturbances", default="{}", help='JSON settings, e.g. \'{"pushes": 1, "drift_speed": 0.01}\'')
    ap.add_argument("--skip-perf", action="store_true")
    ap.add_argument("--json")
    args = ap.parse_args()
    backends = args.backends.split(",")
    dist = Disturbances.from_dict(json.loads(args.disturbances))
    dist = dist if dist.enabled else None
    perf = [] if args.skip_perf else [bench_render_and_steps(b, args.frames, 200) for b in backends]
    print(f"{'backend':10} {'primary ms':>10} {'wrist ms':>9} {'steps/s':>8} {'Hz':>4}")
    for p in perf:
        print(f"{p['backend']:10} {p[f'render_ms_{IMAGE}']:10.1f} {p[f'render_ms_{WRIST_IMAGE}']:9.1f} "
              f"{p['steps_per_s']:8.0f} {p['control_hz']:4.0f}")
    rows = []
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if "robosuite" in backends:
        rows += bench_teacher("robosuite", get_benchmark("robosuite").task_ids(), seeds, args.chunk, disturbances=dist)
    if "metaworld" in backends:
        mw = get_benchmark("metaworld")
        spec = args.metaworld
        tasks = (mw.suite("mt50") if spec == "all" else mw.suite(spec) if spec in mw.suites()
                 else [mw.task(t).id for t in spec.split(",")])
        rows += bench_teacher("metaworld", list(tasks), seeds, args.chunk, disturbances=dist)
    if "so101" in backends:
        so_seeds = list(range(args.first_seed, args.first_seed + args.so101_episodes))
        rows += bench_teacher("so101", ["pick_place"], so_seeds, args.chunk, placements=("id", "ood"),
                              disturbances=dist)
    print(f"\n{'backend':10} {'suite / placement':22} {'success':>9} {'steps':>6} {'decisions (min)':>16}")
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["backend"], r["suite"] if r["backend"] != "so101" else r["placement"]), []).append(r)
    for (b, g), rs in groups.items():
        n, k = sum(r["episodes"] for r in rs), sum(r["successes"] for r in rs)
        steps = np.average([r["mean_steps"] for r in rs], weights=[r["episodes"] for r in rs])
        dec = np.average([r["mean_decisions"] for r in rs], weights=[r["episodes"] for r in rs])
        print(f"{b:10} {g:22} {k:4d}/{n:<4d} {steps:6.0f} {dec:10.1f} ({min(r['min_decisions'] for r in rs)})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"perf": perf, "teacher": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
