"""Seconds per evaluated episode: VLA-only vs VLA-ULAP at rho 0.5 and 1.0 (how much the local path adds
over the simulator), where an episode's time goes (simulation, rendering, VLA, local path, other),
and episodes/min with 1 and 2 local worker processes and with Ray (local cluster), in one run.

Uses an untrained 2-member ULAP (timing does not depend on the weights) on the `lift` task.

    .venv/bin/python bench/bench_eval.py [--episodes 4] [--counts 12,24] [--executors local:1,local:2,ray:2]

Defaults are the full run; smaller `--episodes` / `--counts` give a quicker, noisier one (the executor
table's last count is the steady-state one episodes/min is computed from)."""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def make_train_dir(root: Path) -> str:
    import json

    from ulap.predictor.model import ULAP, ULAPConfig
    from ulap.training.checkpoint import TrainedMember, save_member
    from ulap.training.dataset import NormStats

    cfg = ULAPConfig(horizon=16, action_dim=7, proprio_dim=8, num_views=2, grid=7, num_tasks=1)
    stats = NormStats(action_mean=(0.0,) * 7, action_std=(1.0,) * 7, proprio_mean=(0.0,) * 8,
                      proprio_std=(1.0,) * 8, history_mean=(0.0,) * 7, history_std=(1.0,) * 7)
    for k in range(2):
        import torch
        torch.manual_seed(k)
        save_member(root / "members" / str(k), TrainedMember(config=cfg, stats=stats, state_dict=ULAP(cfg).state_dict(),
                                                             curves=[], selected_epoch=1, partition=None, train_config={}))
    (root / "train.json").write_text(json.dumps({"tasks": ["lift"], "members": 2, "encoder": "efficientnet-lite0",
                                                 "grid": 7}))
    return str(root)


def items(train_dir: str, cond: dict, n: int, base: int = 0) -> list[dict]:
    from ulap.sim.initial_states import make_initial_states

    recs = make_initial_states("lift", "bench", n + base, 7)[base:]
    for r in recs:
        r["state"] = [float(x) for x in r["state"]]
    return [{"condition": cond, "init": r, "camera_size": 224, "chunk_length": 16, "stride": 4, "policy": "teacher",
             "train_dir": train_dir, "backend": "onnx", "threads": 1, "task_index": 0, "save_episode": False}
            for r in recs]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=4, help="episodes per condition in the breakdown table")
    ap.add_argument("--counts", default="12,24", help="episode counts of the steady-state executor calls")
    ap.add_argument("--executors", default="local:1,local:2,ray:2", help="KIND:WORKERS, comma separated")
    args = ap.parse_args(argv)
    try:
        counts = [int(n) for n in args.counts.split(",")]
        executors = [(kind, int(w)) for kind, w in (e.split(":") for e in args.executors.split(","))]
    except ValueError:
        ap.error(f"--counts {args.counts!r} / --executors {args.executors!r}: expected e.g. 12,24 / local:1,ray:2")
    if args.episodes < 1 or min(counts) < 1 or min(w for _, w in executors) < 1:
        ap.error("--episodes, --counts and the worker counts must be positive")
    from pipeline.executors import Executor
    from ulap.analysis.timing import PARTS, time_breakdown
    from ulap.control.conditions import Condition
    from ulap.jobs.evaluate import evaluate_episode

    with tempfile.TemporaryDirectory() as tmp:
        train_dir = make_train_dir(Path(tmp))
        conds = {"vla_only": Condition("vla_only", "vla_only", "vla_only", 16),
                 "rho 0.5": Condition("r05", "ensemble", "fixed", 16, "0.5", 2),
                 "rho 1.0": Condition("r10", "ensemble", "fixed", 16, "1.0", 2)}
        evaluate_episode(items(train_dir, conds["rho 0.5"].to_dict(), 1)[0])  # warm-up: env, ONNX export
        print("| condition | s / episode | steps / episode | s / step | sim | render | VLA | local | other |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, c in conds.items():
            times, steps, timing = [], [], []
            for it in items(train_dir, c.to_dict(), args.episodes):
                t0 = time.perf_counter()
                res = evaluate_episode(it)
                times.append(time.perf_counter() - t0)
                steps.append(res["row"]["steps"])
                timing.append(dict(res["timing"], family=name))
            (b,) = [r for r in time_breakdown(timing) if r["family"] == "ALL"]
            shares = " | ".join(f"{100 * b[f'{k}_share']:.0f} %" for k in PARTS)
            print(f"| {name} | {statistics.mean(times):.3f} | {statistics.mean(steps):.0f} | "
                  f"{sum(times) / sum(steps) * 1000:.1f} ms | {shares} |")
        # one executor per setting, kept warm across its map calls (as in a pipeline run): the first
        # call pays worker start-up (imports, simulator, ONNX export), the next two are steady state at
        # two episode counts (cost per episode should not depend on the count)
        last = counts[-1]
        print(f"\n| executor | first call (2/worker) s | {' | '.join(f'{n} episodes s' for n in counts)} | "
              f"s / episode ({last}) | episodes/min |")
        print("|---|---|" + "---|" * len(counts) + "---|---|")
        per_min, peaks = {}, {}
        for kind, workers in executors:
            ex = Executor(kind, workers, release="ulap.jobs.cache:release")
            ex.begin(f"bench {kind} x{workers}")   # a scope, as the engine opens per stage: peaks per worker
            try:
                calls, base = [(2 * workers, 10)], 20     # (episodes, first initial state) per call
                for n in counts:
                    calls.append((n, base))
                    base += max(n, 20)
                t = []
                for n, base in calls:
                    batch = items(train_dir, conds["rho 0.5"].to_dict(), n, base=base)
                    t0 = time.perf_counter()
                    ex.map(evaluate_episode, batch, desc=f"bench {kind} x{workers}")
                    t.append(time.perf_counter() - t0)
            finally:
                ex.close()
            label = f"{kind} x{workers}"
            peaks[label] = sorted(ex.peaks_mb().values(), reverse=True)
            per_min[label] = last / t[-1] * 60
            print(f"| {label} | {t[0]:.1f} | {' | '.join(f'{x:.1f}' for x in t[1:])} | "
                  f"{t[-1] / last:.3f} | {per_min[label]:.1f} |")
        first = next(iter(per_min))
        print(f"\nthroughput vs {first}: " + ", ".join(f"{k} {v / per_min[first]:.2f}x" for k, v in per_min.items()))
        print("peak resident MB per process that ran items (evaluate, rho 0.5): "
              + "; ".join(f"{k}: {', '.join(f'{mb:.0f}' for mb in v)}" for k, v in peaks.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
