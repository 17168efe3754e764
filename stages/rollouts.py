"""Rollout items and episode files shared by the `collect` and `base` stages (base-policy rollouts and a
learned base's teacher demonstrations are written alike: one MCAP per episode)."""
from __future__ import annotations

from ulap.sim.registry import get_benchmark


def episode_items(p: dict, *, policy: str, split: str, attempts: int) -> list[dict]:
    """One rollout item per (task, attempt) on the train-side initial states of `split`."""
    bench, init, col = p["benchmark"], p["initial_states"], p["collect"]
    return [{"task": t, "split": split, "index": i, "base_seed": init["train_seed"],
             "camera_size": bench["camera_size"], "chunk_length": bench["chunk_length"],
             "exec_horizon": bench["exec_horizon"].get(t, bench["chunk_length"]),
             "stride": bench["stride"], "policy": policy, "image_format": col["image_format"],
             "benchmark": bench["name"], "placement": init["train_placement"],
             "disturbances": dict(bench["disturbances"]) if bench["disturbances"] else None}
            for t in bench["tasks"] for i in range(attempts)]


def write_episodes(ctx, results, folder: str) -> tuple[list[dict], list[dict]]:
    """Each result's MCAP as <folder>/<task>/<index>.mcap, written as the (item index, result) pairs of
    ctx.imap_unordered arrive; (CSV rows with their file, initial-state records), in item order."""
    done = []
    for i, res in results:
        row = dict(res["row"])
        row["file"] = f"{folder}/{row['task']}/{row['index']:04d}.mcap"
        ctx.output(row["file"]).write_bytes(res["mcap"])
        done.append((i, row, dict(res["record"], state=[float(x) for x in res["record"]["state"]])))
    done.sort(key=lambda d: d[0])
    return [row for _, row, _ in done], [record for _, _, record in done]


def teacher_suites(bench: dict) -> dict[str, list[str]]:
    """The suites whose teacher success collect checks: the chain's named suite (e.g. MetaWorld mt10)
    as one, else each task's own suite (robosuite static / dynamic)."""
    if bench["suite"]:
        return {bench["suite"]: list(bench["tasks"])}
    out: dict[str, list[str]] = {}
    for t in bench["tasks"]:
        out.setdefault(get_benchmark(bench["name"]).task(t).suite, []).append(t)
    return out


def by_task(item) -> str:
    """Context.map's group for per-episode items (dicts with a task, or evaluate's EvalItem): one task's
    items run one after another, so a worker holds one simulator at a time (ulap/jobs/cache.py LIMITS)."""
    return item["task"] if isinstance(item, dict) else item.task
