"""`base` stage: the chain's learned base policy (ulap/learned), when collect.policy = "learned".

Scripted-teacher demonstrations on `base.demo_set` initial states (MCAP per episode, as `collect` writes
them), their features from the base's own frozen encoder (base.encoder / grid / backend; float16
safetensors as `encode` writes them), and behaviour cloning of the base on the successful ones, as a job
that reads those files (in a worker, or in process with --workers 1). Any other collect.policy writes only base.json
{"enabled": false}: the chain's VLA is a scripted teacher or a remote server.
"""
from __future__ import annotations

import json
import math

import numpy as np

from safetensors.numpy import save_file

from ulap.io.tables import COLLECT_EPISODES, FEATURES, write_csv
from ulap.jobs.collect import collect_episode
from ulap.jobs.encode import encode_episode
from ulap.jobs.train import train_base_job
from ulap.learned.config import BaseTrainSettings, act_baseline_width
from ulap.learned.train import CURVE_COLUMNS, FORMAT, META, load_base, save_base
from ulap.training.checkpoint import selected_row

from stages.rollouts import by_task, episode_items, teacher_suites, write_episodes


def run(ctx):
    p = ctx.params
    bench, base = p["benchmark"], p["base"]
    enc = {"encoder": base["encoder"], "grid": base["grid"], "backend": base["backend"], "theia_path": ""}
    if p["collect"]["policy"] != "learned":
        ctx.output(META).write_text(json.dumps({"format": FORMAT, "enabled": False}, sort_keys=True) + "\n")
        ctx.count("enabled", 0)
        return
    tasks = list(bench["tasks"])
    ok = _demonstrations(ctx, p)
    feature_rows = _demo_features(ctx, ok, enc)
    settings = BaseTrainSettings(epochs=base["epochs"], batch_size=base["batch_size"], lr=base["lr"],
                                 weight_decay=base["weight_decay"], kl_weight=base["kl_weight"], seed=base["seed"],
                                 threads=base["threads"], max_train_examples=base["max_train_examples"])
    # behaviour cloning as one job reading the feature files (the stage holds no examples itself)
    (res,) = ctx.map(train_base_job, [{"feature_dir": str(ctx.out), "rows": feature_rows, "tasks": tasks,
                                       "chunk": base["chunk"], "stride": base["stride"], "architecture": base["architecture"],
                                       "size": base["size"], "settings": settings.to_dict()}], desc="base training",
                    fresh=True)
    trained = res["trained"]
    save_base(ctx.out, trained, encoder=dict(enc), benchmark=bench["name"],
              extra={"demos_per_task": base["demos"], "demo_set": base["demo_set"], "size": base["size"],
                     "stride": base["stride"],
                     "train_settings": settings.to_dict()})
    cols = [c for c in CURVE_COLUMNS if c != "seconds"]
    write_csv(ctx.output("curves.csv"), cols, [{c: r[c] for c in cols} for r in trained.curves])
    ctx.output("timing.json").write_text(json.dumps({"train_seconds": res["seconds"], "epoch_seconds":
                                                     [r["seconds"] for r in trained.curves]}, indent=1) + "\n")
    ctx.mark_volatile("timing.json")
    _check_saved_base(ctx, res, ok)


def _demonstrations(ctx, p: dict) -> list[dict]:
    """Teacher demonstrations on the `base.demo_set` states (demos/, demos.csv, initial_states.json) and
    the teacher's success per suite; returns the successful episodes' rows."""
    bench, base = p["benchmark"], p["base"]
    items = [dict(i, stride=base["stride"]) for i in
             episode_items(p, policy="teacher", split=base["demo_set"], attempts=base["demos"])]
    rows, records = write_episodes(ctx, ctx.imap_unordered(collect_episode, items, desc="demonstrations", group=by_task), "demos")
    COLLECT_EPISODES.write(ctx.output("demos.csv"), rows)
    ctx.output("initial_states.json").write_text(json.dumps(records, sort_keys=True) + "\n")
    ctx.check("demonstrations", len(bench["tasks"]) * base["demos"], len(rows))
    for suite, members in teacher_suites(bench).items():
        mine = [r for r in rows if r["task"] in members]
        rate = sum(r["success"] for r in mine) / len(mine)
        ctx.count(f"demo_success_rate/{suite}", round(rate, 6))
    return [r for r in rows if r["success"] == 1]


def _demo_features(ctx, ok: list[dict], enc: dict) -> list[dict]:
    """The base's own frozen-encoder features of the successful demonstrations (demo_features/,
    demo_features.csv); returns the table's rows."""
    # fresh: the demonstrations' simulators go first; each episode's features are written as they arrive
    items = [{"path": str(ctx.output(r["file"])), "encoder": enc["encoder"], "grid": enc["grid"],
              "backend": enc["backend"], "theia_path": enc["theia_path"]} for r in ok]
    done = []
    for i, f in ctx.imap_unordered(encode_episode, items, desc="demonstration features", fresh=True):
        rel = ok[i]["file"].replace("demos/", "demo_features/", 1).replace(".mcap", ".safetensors")
        save_file(f, str(ctx.output(rel)))
        done.append((i, rel, len(f["frame_steps"]), len(f["actions"])))
    done.sort(key=lambda d: d[0])
    feature_rows = []
    for i, rel, frames, steps in done:
        r = ok[i]
        ctx.check(f"frames of {r['init_id']}", r["frames"], frames)
        feature_rows.append({"task": r["task"], "init_id": r["init_id"], "file": rel, "frames": frames, "steps": steps})
    FEATURES.write(ctx.output("demo_features.csv"), feature_rows)
    return feature_rows


def _check_saved_base(ctx, res: dict, ok: list[dict]) -> None:
    """The saved checkpoint read back against the training's own numbers, and the stage's counts."""
    base, trained = ctx.params["base"], res["trained"]
    again = load_base(ctx.out)
    ctx.check("base stats from the training partition", res["stats"], again.trained.stats.to_dict())
    best = selected_row(trained.curves, "val_l1")
    ctx.check("base selected epoch = argmin validation L1", best["epoch"], again.trained.selected_epoch)
    if base["architecture"] == "act" and base["size"] != "tiny":
        ctx.require("base wider than the ACT baseline", again.trained.config.dim_model > act_baseline_width(),
                    f"width {again.trained.config.dim_model} <= the ACT baseline's {act_baseline_width()}")
    ctx.check("base chunk = base.chunk", base["chunk"], again.chunk)
    ctx.count("enabled", 1)
    ctx.count("parameters", again.parameters())
    ctx.count("chunk", again.chunk)
    ctx.count("demonstrations/successful", len(ok))
    ctx.count("examples/train", res["examples"]["train"])
    ctx.count("examples/val", res["examples"]["val"])
    ctx.count("selected_epoch", again.trained.selected_epoch)
    ctx.count("val_l1", best["val_l1"] if math.isfinite(best["val_l1"]) else None)
    ctx.count("frames", int(np.sum([r["frames"] for r in ok])) if ok else 0)
