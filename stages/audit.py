"""`audit` stage: build the eval initial states and prove them disjoint from the recorded train ones, the
collect rollouts' and a learned base's demonstrations' (paper App. B, VLA-JEPA: no overlap, L-infinity
tolerance 1e-4). Any overlap fails the stage."""
from __future__ import annotations

import json

from ulap.io.tables import AUDIT
from ulap.jobs.envs import initial_states_job
from ulap.sim.initial_states import audit_disjoint


def eval_tasks(evaluate: dict) -> list[str]:
    tasks = list(evaluate["tasks"])
    lat = evaluate.get("latency")
    if lat and lat["task"] not in tasks:
        tasks.append(lat["task"])
    return tasks


def run(ctx):
    init, ev = ctx.params["initial_states"], ctx.params["evaluate"]
    train = json.loads(ctx.input("collect").file("initial_states.json").read_text())
    base = ctx.input("base")
    if "initial_states.json" in base.files:   # a learned base's demonstrations are training data too
        train += json.loads(base.file("initial_states.json").read_text())
    items = []
    for task in eval_tasks(ev):
        count = init["eval_count"]
        if ev.get("latency") and task == ev["latency"]["task"]:
            count = max(count, ev["latency"]["episodes"])
        items.append({"benchmark": ctx.params["benchmark"]["name"], "task": task, "set": init["eval_set"],
                      "count": count, "seed": init["eval_seed"], "placement": init["eval_placement"]})
    records = [r for task_records in ctx.map(initial_states_job, items, desc="eval states") for r in task_records]
    train = [r for r in train if r["task"] in {e["task"] for e in records}]
    train, skipped = comparable(train, records)
    report = audit_disjoint(train, records, tol=ctx.params["audit"]["tolerance"])
    if skipped:   # imported datasets (collect.source = "lerobot:PATH") without a simulator state
        report["skipped"] = skipped
        ctx.require("train/eval disjointness of dataset episodes", True,
                    f"skipped for {len(skipped)} train episode(s), first {skipped[0]['train_id']}: {skipped[0]['reason']}")
    ctx.output("eval_states.json").write_text(json.dumps(records, sort_keys=True) + "\n")
    ctx.output("audit.json").write_text(json.dumps(report, sort_keys=True, indent=1) + "\n")
    rows = [{"task": t, "train": e["train"], "eval": e["eval"], "min_linf": e["min_distance"],
             "nearest_train": (e["nearest"] or [{}])[0].get("train_id", ""),
             "nearest_eval": (e["nearest"] or [{}])[0].get("eval_id", "")} for t, e in sorted(report["tasks"].items())]
    AUDIT.write(ctx.output("audit.csv"), rows)
    for r in rows:
        ctx.count(f"min_linf/{r['task']}", r["min_linf"])
    v = report["violations"]
    ctx.require("train/eval initial states disjoint", not v,
                f"{len(v)} train/eval pairs within L-inf {report['tol']}: first {v[0]['task']} "
                f"train {v[0]['train_id']} vs eval {v[0]['eval_id']} at distance {v[0]['distance']:.3g}" if v else "")


def comparable(train: list[dict], evals: list[dict]) -> tuple[list[dict], list[dict]]:
    """(train records whose initial state can be compared with the simulator's eval states, the
    others with the reason): a dataset episode may have no simulator state or one of another size."""
    sizes = {e["task"]: len(e["state"]) for e in evals}
    keep, skipped = [], []
    for r in train:
        state = r.get("state")
        if state is None or len(state) == 0:
            reason = "the dataset has no initial simulator state (collect.lerobot.initial_state unset)"
        elif len(state) != sizes[r["task"]]:
            reason = (f"its initial state has {len(state)} values, the simulator's {r['task']} state "
                      f"{sizes[r['task']]}")
        else:
            keep.append(r)
            continue
        skipped.append({"task": r["task"], "train_id": r["id"], "reason": reason})
    return keep, skipped
