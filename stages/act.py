"""`act` stage: the ACT baseline (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison") trained on the
encode stage's frozen features with ULAP's episode split (member 0's partition, train.split_seed) and
validation selection; `evaluate` runs it for the `act_rho<r>` baselines. act.enabled = false writes only
act.json {"enabled": false}."""
from __future__ import annotations

import json
import math

from ulap.baselines.act.model import PAPER_PARAMETERS, paper_size_parameters, parameter_count
from ulap.baselines.act.train import CURVE_COLUMNS, FORMAT, META, load_act, save_act
from ulap.io.tables import FEATURES, write_csv
from ulap.jobs.train import train_act_job
from ulap.training.checkpoint import selected_row


def run(ctx):
    a, bench = ctx.params["act"], ctx.params["benchmark"]
    if not a["enabled"]:
        ctx.output(META).write_text(json.dumps({"format": FORMAT, "enabled": False}, sort_keys=True) + "\n")
        ctx.count("enabled", 0)
        return
    feats = ctx.input("encode")
    # training as one job in a worker: its examples and allocator pages never sit in the run's process
    (res,) = ctx.map(train_act_job, [{"feature_dir": str(feats.path), "rows": FEATURES.read(feats.file("features.csv")),
                                      "tasks": list(bench["tasks"]), "horizon": bench["chunk_length"],
                                      "stride": bench["stride"], "split_seed": ctx.params["train"]["split_seed"],
                                      "act": dict(a)}], desc="ACT training", fresh=True)
    trained = res["trained"]
    save_act(ctx.out, trained)
    cols = [c for c in CURVE_COLUMNS if c != "seconds"]      # wall clock goes to the volatile timing.json
    write_csv(ctx.output("curves.csv"), cols, [{c: r[c] for c in cols} for r in trained.curves])
    ctx.output("timing.json").write_text(json.dumps({"train_seconds": res["seconds"], "epoch_seconds":
                                                     [r["seconds"] for r in trained.curves]}, indent=1) + "\n")
    ctx.mark_volatile("timing.json")
    again = load_act(ctx.out)
    ctx.check("ACT stats from the training partition", res["stats"], again.stats.to_dict())
    best = selected_row(trained.curves, "val_l1")
    ctx.check("ACT selected epoch = argmin validation L1", best["epoch"], again.selected_epoch)
    config = again.config
    ctx.count("parameters", parameter_count(again.build_model()))
    size = paper_size_parameters(config.action_dim, config.proprio_dim, config.num_views, config.num_tasks)
    ctx.count("paper_size/parameters_lerobot_equivalent", size["lerobot"])
    ctx.count("paper_size/parameters_frozen_features", size["ours"])
    ctx.count("paper_size/parameters_paper", int(PAPER_PARAMETERS))
    ctx.count("examples/train", res["examples"]["train"])
    ctx.count("examples/val", res["examples"]["val"])
    ctx.count("selected_epoch", again.selected_epoch)
    ctx.count("val_l1", best["val_l1"] if math.isfinite(best["val_l1"]) else None)
