"""`collect` stage: base-policy rollouts (scripted teacher, learned base, remote VLA) on the train initial
states, one MCAP each."""
from __future__ import annotations

import json
import os
from pathlib import Path

from ulap.io.tables import COLLECT_EPISODES, write_csv
from ulap.jobs.collect import collect_episode, interleaving_job
from ulap.jobs.lerobot_import import import_dataset

from stages.inputs import base_policy
from stages.rollouts import by_task, episode_items, teacher_suites, write_episodes


def run(ctx):
    bench, init, col = ctx.params["benchmark"], ctx.params["initial_states"], ctx.params["collect"]
    if col["source"] != "simulator":   # collect.source = "lerobot:PATH": a recorded dataset, no rollouts
        return run_import(ctx)
    items = episode_items(ctx.params, policy=base_policy(ctx), split=init["train_set"], attempts=col["attempts"])
    rows, records = write_episodes(ctx, ctx.imap_unordered(collect_episode, items, desc="episodes", group=by_task), "episodes")
    COLLECT_EPISODES.write(ctx.output("episodes.csv"), rows)
    ctx.output("initial_states.json").write_text(json.dumps(records, sort_keys=True) + "\n")

    ctx.check("episodes", len(bench["tasks"]) * col["attempts"], len(rows))
    ctx.check("policy calls = decisions", sum(r["decisions"] for r in rows), sum(r["policy_calls"] for r in rows))
    for task in bench["tasks"]:
        mine = [r for r in rows if r["task"] == task]
        ctx.count(f"success_rate/{task}", round(sum(r["success"] for r in mine) / len(mine), 6))
    learned = col["policy"] == "learned"
    for suite, tasks in teacher_suites(bench).items():
        mine = [r for r in rows if r["task"] in tasks]
        n_ok = sum(r["success"] for r in mine)
        rate = n_ok / len(mine)
        ctx.count(f"suite_success_rate/{suite}", round(rate, 6))
        if learned:   # a learned base's success is a result (reported per suite), not an acceptance test
            ctx.require(f"successful base rollouts on suite {suite}", n_ok >= 1,
                        f"suite {suite}: the learned base succeeded in 0/{len(mine)} rollouts; ULAP trains on "
                        f"successful ones only (paper App. B)")
            continue
        ctx.require(f"teacher success on suite {suite}", rate >= col["min_success_rate"],
                    f"suite {suite} ({len(tasks)} task(s)): teacher succeeded in {n_ok}/{len(mine)} = {rate:.1%}, "
                    f"below collect.min_success_rate {col['min_success_rate']:.0%}")
    ctx.count("episodes", len(rows))
    ctx.count("successes", sum(r["success"] for r in rows))
    ctx.count("frames", sum(r["frames"] for r in rows))
    if col["policy"] == "teacher" and col["interleaving_states"]:
        check_interleaving(ctx)


def check_interleaving(ctx) -> None:
    """The teacher must take over after another policy acted (ulap/control/interleaving.py): per task,
    the nudged teacher on the local decisions at rho 0.5 and 0.75 matches VLA-only within one episode on
    the chain's first collect.interleaving_states train initial states."""
    bench, init, col = ctx.params["benchmark"], ctx.params["initial_states"], ctx.params["collect"]
    items = [{"benchmark": bench["name"], "task": t, "split": init["train_set"], "states": col["interleaving_states"],
              "base_seed": init["train_seed"], "placement": init["train_placement"],
              "chunk_length": bench["chunk_length"], "exec_horizon": bench["exec_horizon"].get(t, bench["chunk_length"]),
              "disturbances": dict(bench["disturbances"]) if bench["disturbances"] else None} for t in bench["tasks"]]
    results = ctx.map(interleaving_job, items, desc="interleaving check", group=by_task)
    conditions = list(results[0]["successes"]) if results else []
    write_csv(ctx.output("interleaving.csv"), ["task", "episodes", *conditions, "passed"],
              [{"task": r["task"], "episodes": r["episodes"], **r["successes"], "passed": int(r["passed"])}
               for r in results])
    for r in results:
        got = ", ".join(f"{c} {n}/{r['episodes']}" for c, n in r["successes"].items())
        ctx.count(f"interleaving/{r['task']}", dict(r["successes"]))
        ctx.require(f"teacher interleaving on {r['task']}", r["passed"],
                    f"{r['task']}: nudged teacher on the local decisions: {got}; a rho trails VLA-only by more "
                    f"than one episode (the teacher cannot take over after another policy acted)")


def run_import(ctx):
    """The successful episodes of a LeRobot v3.0 dataset, written as the rollouts would be."""
    bench, col = ctx.params["benchmark"], ctx.params["collect"]
    results, summary = import_dataset(ctx.data_path(col["lerobot"]["path"]), col["lerobot"], bench,
                                      col["image_format"])
    rows, records = [], []
    for res in results:
        row = dict(res["row"], file=f"episodes/{res['row']['task']}/{res['row']['index']:04d}.mcap")
        ctx.output(row["file"]).write_bytes(res["mcap"])
        rows.append(row)
        state = res["record"].get("state")
        records.append(dict(res["record"], state=None if state is None else [float(x) for x in state]))
    COLLECT_EPISODES.write(ctx.output("episodes.csv"), rows)
    ctx.output("initial_states.json").write_text(json.dumps(records, sort_keys=True) + "\n")

    ctx.check("episodes = successful dataset episodes", sum(summary["successes"].values()), len(rows))
    ctx.check("unique episode files", len(rows), len({r["file"] for r in rows}))
    ctx.check("policy calls = decisions", sum(r["decisions"] for r in rows), sum(r["policy_calls"] for r in rows))
    for task in bench["tasks"]:
        n, ok = summary["episodes"][task], summary["successes"][task]
        rate = ok / n if n else 0.0
        ctx.count(f"success_rate/{task}", round(rate, 6))
        ctx.require(f"dataset success on {task}", n > 0 and rate >= col["min_success_rate"],
                    f"{task}: the dataset has {ok} successful of {n} episodes = {rate:.1%}, below "
                    f"collect.min_success_rate {col['min_success_rate']:.0%}" if n else
                    f"{task}: the dataset {summary['name']} has no episode of this task")
    ctx.count("dataset_episodes", sum(summary["episodes"].values()))
    ctx.count("dataset_other_tasks", summary["other_tasks"])
    ctx.count("episodes", len(rows))
    ctx.count("successes", len(rows))
    ctx.count("frames", sum(r["frames"] for r in rows))
