"""The `collect` stage's other source: the successful episodes of a LeRobot v3.0 dataset instead of
base-policy rollouts (paper §3 Method, "Training": the predictor is supervised "with demonstrations
or successful base-policy rollouts"; a recorded dataset of either serves). Writes what `collect_episode` returns: the CSV row, the
MCAP bytes and the initial-state record, so encode/train run unchanged.

Our own exports (`ulap export lerobot`) carry the episode's MCAP metadata, initial simulator state,
returned chunks, final state, collect row and initial-state record in `ulap/*` episode columns and
the encoded frames as they were: they import back byte-identical. Other datasets: the benchmark task
comes from collect.lerobot.task or the dataset's task text (a task id or a task's instruction), frames
are kept every benchmark.stride steps, and the initial simulator state (for the audit) only where
collect.lerobot.initial_state names a feature.
"""
from __future__ import annotations

import io
import json

import numpy as np
from PIL import Image

from ulap.io.episodes import episode_bytes, image_format_of
from ulap.io.lerobot import DatasetError, FeatureMap, LeRobotDataset
from ulap.io.observation import IMAGE, WRIST_IMAGE
from ulap.sim.robosuite_tasks import task_spec

SPLIT = "lerobot"   # split name of episodes imported from another dataset


def feature_map(p: dict) -> FeatureMap:
    return FeatureMap(primary=p["primary"], wrist=p["wrist"], state=p["state"], action=p["action"],
                      success=p["success"], all_successful=p["all_successful"], initial_state=p["initial_state"])


def _task_of(ds_ep_task: str, ulap: dict, forced: str | None, tasks: list[str], where: str) -> str:
    if forced:
        return forced
    if ulap.get("task"):
        return str(ulap["task"])
    for t in tasks:
        if ds_ep_task in (t, task_spec(t).instruction):
            return t
    raise DatasetError(f"{where}: task {ds_ep_task!r} names no task of benchmark.tasks {tasks} (by id or "
                       f"instruction); set collect.lerobot.task")


def import_dataset(root, mapping: dict, bench: dict, image_format: str) -> tuple[list[dict], dict]:
    """([{row, mcap, record}] for the successful episodes of benchmark tasks, summary).

    summary: {"episodes": {task: dataset episodes}, "successes": {task: successful ones},
    "other_tasks": episodes of tasks outside benchmark.tasks, "name": dataset directory name}."""
    ds = LeRobotDataset(root, feature_map(mapping))
    tasks, size, stride = list(bench["tasks"]), int(bench["camera_size"]), int(bench["stride"])
    for v in (mapping["primary"], mapping["wrist"]):
        if ds.image_size(v) != (size, size):
            raise DatasetError(f"{ds.root / 'meta/info.json'}: feature {v!r} is {ds.image_size(v)[0]}x"
                               f"{ds.image_size(v)[1]}, expected {size}x{size} (benchmark.camera_size)")

    def frame_steps(m: dict, length: int):
        steps = m.get("ulap/frame_steps")
        return [int(s) for s in steps] if steps else list(range(0, length, stride))

    assigned = {}
    for m in ds.episodes:
        ulap = {k.removeprefix("ulap/"): v for k, v in m.items() if k.startswith("ulap/")}
        assigned[m["episode_index"]] = _task_of(ds.task_text(m), ulap, mapping["task"], tasks,
                                                f"{ds.root}: episode {m['episode_index']}")
    summary = {"episodes": {t: 0 for t in tasks}, "successes": {t: 0 for t in tasks}, "other_tasks": 0,
               "name": ds.root.name}
    summary["other_tasks"] = sum(t not in tasks for t in assigned.values())
    results = []
    for ep in ds.iter_episodes(frame_steps, select=lambda m, text: assigned[m["episode_index"]] in tasks):
        task = assigned[ep.index]
        summary["episodes"][task] += 1
        if not ep.success:
            continue
        summary["successes"][task] += 1
        results.append(_result(ep, task, bench, image_format, ds))
    return results, summary


def _frame(data, image_format: str):
    """Encoded PNG/JPEG bytes stay as they are; other encodings and decoded video frames are encoded."""
    if isinstance(data, bytes):
        return data if image_format_of(data) in ("png", "jpeg") else np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    return data


def _result(ep, task: str, bench: dict, image_format: str, ds) -> dict:
    H = int(bench["chunk_length"])
    exec_h = int(bench["exec_horizon"].get(task, H))
    views = (ds.fmap.primary, ds.fmap.wrist)
    frames = [{"step": s, IMAGE: _frame(ds_p, image_format), WRIST_IMAGE: _frame(ds_w, image_format)}
              for s, ds_p, ds_w in zip(ep.frame_steps, ep.frames[views[0]], ep.frames[views[1]])]
    first = frames[0][IMAGE] if frames else None
    fmt = image_format_of(first) if isinstance(first, bytes) else image_format
    ulap = ep.ulap
    states = ep.states
    if ulap.get("final_state") is not None:   # our exports: the state after the last action
        states = np.concatenate([states, np.asarray([ulap["final_state"]], np.float32)])
    own = ulap.get("metadata") is not None
    if own:
        meta = json.loads(ulap["metadata"])
        meta.pop("image_format", None)   # episode_bytes writes the frames' own format
        meta.update(chunk_length=H, exec_horizon=exec_h, stride=int(bench["stride"]))
        chunks = [dict(c, chunk=np.asarray(c["chunk"], np.float32)) for c in json.loads(ulap.get("chunks") or "[]")]
        row = json.loads(ulap["row"]) if ulap.get("row") else {}
        record = json.loads(ulap["initial_record"]) if ulap.get("initial_record") else None
    else:
        meta, chunks, row, record = {}, [], {}, None
    init_id = row.get("init_id") or meta.get("init_id") or f"{task}/{SPLIT}/{ep.index:04d}"
    index = int(row.get("index", ep.index))
    seed = int(row.get("seed", meta.get("seed", 0)))
    if not own:
        meta = {"task": task, "split": SPLIT, "init_id": init_id, "seed": seed,
                "policy": f"lerobot:{ds.root.name}", "chunk_length": H, "exec_horizon": exec_h,
                "stride": int(bench["stride"]), "instruction": ep.task_text or task_spec(task).instruction,
                "camera_size": int(bench["camera_size"]), "success": True, "steps": ep.length, "decisions": 0,
                "schedule": "", "vla_calls": 0, "local_calls": 0, "control_freq": ds.fps,
                "lerobot_episode_index": ep.index}
    episode = {"initial_state": np.asarray(ep.initial_state or [], np.float64), "frames": frames, "states": states,
               "chunks": chunks, "actions": ep.actions, "sources": ep.sources, "metadata": meta}
    out_row = {"task": task, "split": row.get("split", meta.get("split", SPLIT)), "init_id": init_id, "index": index,
               "seed": seed, "success": 1, "steps": ep.length, "decisions": int(row.get("decisions", len(chunks))),
               "policy_calls": int(row.get("policy_calls", len(chunks))), "frames": len(frames),
               "infra_retries": int(row.get("infra_retries", 0))}
    if record is None:
        record = {"id": init_id, "task": task, "split": out_row["split"], "index": index, "seed": seed,
                  "base_seed": 0, "source": f"lerobot:{ds.root.name}",
                  "state": None if ep.initial_state is None else [float(x) for x in ep.initial_state]}
    return {"row": out_row, "mcap": episode_bytes(episode, image_format=fmt), "record": record}
