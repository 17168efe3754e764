"""`act` stage: the ACT baseline (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison") trained on the
encode stage's frozen features with ULAP's episode split (member 0's partition, train.split_seed) and
validation selection; `evaluate` runs it for the `act_rho<r>` baselines. act.enabled = false writes only
act.json {"enabled": false}."""
from __future__ import annotations

import json
import math
import sys
import time

from ulap.baselines.act.model import PAPER_PARAMETERS, paper_size_parameters, parameter_count
from ulap.baselines.act.train import (
    CURVE_COLUMNS,
    FORMAT,
    META,
    ACTTrainConfig,
    config_for,
    load_act,
    save_act,
    train_act,
)
from ulap.io.tables import FEATURES, write_csv
from ulap.jobs.train import examples_for
from ulap.training.checkpoint import selected_row
from ulap.training.dataset import compute_stats, member_partitions


def run(ctx):
    a, bench = ctx.params["act"], ctx.params["benchmark"]
    if not a["enabled"]:
        ctx.output(META).write_text(json.dumps({"format": FORMAT, "enabled": False}, sort_keys=True) + "\n")
        ctx.count("enabled", 0)
        return
    feats = ctx.input("encode")
    tasks = list(bench["tasks"])
    ex = examples_for({"feature_dir": str(feats.path), "rows": FEATURES.read(feats.file("features.csv")),
                       "tasks": tasks, "horizon": bench["chunk_length"], "stride": bench["stride"]})
    # the same episode split as ULAP (App. B): member 0's partition of train.split_seed
    part = member_partitions(ex.episode_task_map(), ctx.params["train"]["split_seed"], [0])[0]
    config = config_for(a["size"], ex, len(tasks), a["kl_weight"])
    tc = ACTTrainConfig(epochs=a["epochs"], batch_size=a["batch_size"], lr=a["lr"], weight_decay=a["weight_decay"],
                        seed=a["seed"], threads=a["threads"], max_train_examples=a["max_train_examples"])

    def progress(row):
        print(f"[act] epoch {row['epoch']}/{row['epochs']} loss {row['train_loss']:.4f} (l1 {row['train_l1']:.4f} "
              f"kl {row['train_kl']:.4f}) val l1 {row['val_l1']:.4f} selected {row['selected_epoch']}",
              file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    trained = train_act(ex, part, config, tc, tasks, progress)
    seconds = time.perf_counter() - t0
    save_act(ctx.out, trained)
    cols = [c for c in CURVE_COLUMNS if c != "seconds"]      # wall clock goes to the volatile timing.json
    write_csv(ctx.output("curves.csv"), cols, [{c: r[c] for c in cols} for r in trained.curves])
    ctx.output("timing.json").write_text(json.dumps({"train_seconds": seconds, "epoch_seconds":
                                                     [r["seconds"] for r in trained.curves]}, indent=1) + "\n")
    ctx.mark_volatile("timing.json")
    again = load_act(ctx.out)
    ctx.check("ACT stats from the training partition", compute_stats(ex, part.train).to_dict(), again.stats.to_dict())
    best = selected_row(trained.curves, "val_l1")
    ctx.check("ACT selected epoch = argmin validation L1", best["epoch"], again.selected_epoch)
    ctx.count("parameters", parameter_count(again.build_model()))
    size = paper_size_parameters(config.action_dim, config.proprio_dim, config.num_views, config.num_tasks)
    ctx.count("paper_size/parameters_lerobot_equivalent", size["lerobot"])
    ctx.count("paper_size/parameters_frozen_features", size["ours"])
    ctx.count("paper_size/parameters_paper", int(PAPER_PARAMETERS))
    ctx.count("examples/train", len(ex.rows(part.train)))
    ctx.count("examples/val", len(ex.rows(part.val)))
    ctx.count("selected_epoch", again.selected_epoch)
    ctx.count("val_l1", best["val_l1"] if math.isfinite(best["val_l1"]) else None)
